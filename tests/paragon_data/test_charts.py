"""Inline SVG charts: well-formed, scaled to the data, labels escaped."""

from __future__ import annotations

import xml.etree.ElementTree as ET

from paragon_data.charts import Bar, Series, bar_chart, line_chart

SVG = "{http://www.w3.org/2000/svg}"


def test_line_chart_is_valid_svg_with_one_polyline_per_series() -> None:
    svg = line_chart("loss", [Series("train", [0, 1, 2], [3.0, 2.0, 1.5]), Series("val", [0, 2], [3.2, 1.9])])
    root = ET.fromstring(svg)
    lines = root.findall(f"{SVG}polyline")
    assert len(lines) == 2
    first = [tuple(map(float, p.split(","))) for p in lines[0].get("points").split()]
    assert first[0][0] < first[-1][0] and first[0][1] < first[-1][1], "x grows right, falling loss goes down"


def test_bar_chart_heights_follow_values_and_spread_draws_error_bars() -> None:
    svg = bar_chart(
        "success", [("single", [Bar("ft", 0.8, 0.05), Bar("base", 0.4)]), ("comp", [Bar("ft", 0.6, 0.02)])], y_max=1.0
    )
    root = ET.fromstring(svg)
    heights = [float(r.get("height")) for r in root.findall(f"{SVG}rect") if r.find(f"{SVG}title") is not None]
    assert heights[0] == 2 * heights[1]
    assert len([ln for ln in root.findall(f"{SVG}line") if ln.get("stroke") == "#222"]) == 2


def test_labels_from_data_are_escaped() -> None:
    svg = bar_chart("<b>x</b>", [("<script>alert(1)</script>", [Bar("a&b", 0.5)])])
    assert "<script>" not in svg and "&lt;script&gt;" in svg and "a&amp;b" in svg
    ET.fromstring(svg)


def test_empty_data_says_so() -> None:
    assert "no data" in line_chart("loss", [])
