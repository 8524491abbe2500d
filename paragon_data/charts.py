"""Small, dependency-free SVG charts for self-contained HTML reports.

Reports must open anywhere without a network, so charts are inline SVG built here rather than
a JavaScript library from a CDN. Two kinds cover what the reports show: line charts (loss
curves) and bar charts with error bars (success per category, with the spread over repeats).
Every label is escaped: names can come from data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from html import escape
from typing import Sequence

PALETTE = ("#2f6db5", "#d9772b", "#3a9a5b", "#b8433f", "#7d5ba6", "#8c6d3f", "#d16ba5", "#6c757d")
WIDTH, HEIGHT = 640, 300
MARGIN_LEFT, MARGIN_RIGHT, MARGIN_TOP, MARGIN_BOTTOM = 56, 16, 28, 56


@dataclass(frozen=True)
class Series:
    """One named line: x and y values of equal length."""

    name: str
    x: Sequence[float]
    y: Sequence[float]


@dataclass(frozen=True)
class Bar:
    """One bar of a group: its series name, value and optional spread (drawn as ± error bar)."""

    series: str
    value: float
    spread: float = 0.0


def _nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """Round tick values covering [lo, hi]."""
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / count
    step = 10 ** math.floor(math.log10(raw))
    step *= next(m for m in (1, 2, 2.5, 5, 10) if m * step >= raw)
    first = math.floor(lo / step) * step
    ticks, value = [], first
    while value <= hi + step * 1e-9:
        ticks.append(round(value, 10))
        value += step
    if ticks[-1] < hi - step * 1e-9:  # the axis must reach the data's maximum, not stop below it
        ticks.append(round(ticks[-1] + step, 10))
    return ticks


def _frame(title: str, y_ticks: list[float], y_of, y_label: str) -> list[str]:
    """The SVG header, title, horizontal grid and y axis labels."""
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {WIDTH} {HEIGHT}" role="img" '
        f'aria-label="{escape(title)}" class="chart">',
        f'<text x="{WIDTH / 2}" y="18" text-anchor="middle" font-size="14" font-weight="bold">{escape(title)}</text>',
    ]
    for tick in y_ticks:
        y = y_of(tick)
        parts.append(f'<line x1="{MARGIN_LEFT}" x2="{WIDTH - MARGIN_RIGHT}" y1="{y:.1f}" y2="{y:.1f}" stroke="#ddd"/>')
        parts.append(f'<text x="{MARGIN_LEFT - 6}" y="{y + 4:.1f}" text-anchor="end" font-size="11">{tick:g}</text>')
    parts.append(
        f'<text x="14" y="{HEIGHT / 2}" font-size="11" transform="rotate(-90 14 {HEIGHT / 2})" '
        f'text-anchor="middle">{escape(y_label)}</text>'
    )
    return parts


def _legend(names: Sequence[str]) -> list[str]:
    parts = []
    for i, name in enumerate(names):
        x = MARGIN_LEFT + i * 140
        colour = PALETTE[i % len(PALETTE)]
        parts.append(f'<rect x="{x}" y="{HEIGHT - 16}" width="10" height="10" fill="{colour}"/>')
        parts.append(f'<text x="{x + 14}" y="{HEIGHT - 7}" font-size="11">{escape(name)}</text>')
    return parts


def line_chart(title: str, series: Sequence[Series], x_label: str = "", y_label: str = "") -> str:
    """An SVG line chart of one or more series sharing the axes."""
    points = [(x, y) for s in series for x, y in zip(s.x, s.y) if math.isfinite(y)]
    if not points:
        return f"<p>{escape(title)}: no data</p>"
    xs, ys = zip(*points)
    x_lo, x_hi = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    y_ticks = _nice_ticks(min(ys), max(ys))
    plot_w = WIDTH - MARGIN_LEFT - MARGIN_RIGHT
    plot_h = HEIGHT - MARGIN_TOP - MARGIN_BOTTOM

    def x_of(x: float) -> float:
        return MARGIN_LEFT + (x - x_lo) / (x_hi - x_lo) * plot_w

    def y_of(y: float) -> float:
        return MARGIN_TOP + (1 - (y - y_ticks[0]) / (y_ticks[-1] - y_ticks[0])) * plot_h

    parts = _frame(title, y_ticks, y_of, y_label)
    for tick in _nice_ticks(x_lo, x_hi):
        if x_lo <= tick <= x_hi:
            parts.append(
                f'<text x="{x_of(tick):.1f}" y="{HEIGHT - MARGIN_BOTTOM + 16}" text-anchor="middle" '
                f'font-size="11">{tick:g}</text>'
            )
    parts.append(
        f'<text x="{WIDTH / 2}" y="{HEIGHT - 24}" text-anchor="middle" font-size="11">{escape(x_label)}</text>'
    )
    for i, s in enumerate(series):
        coords = " ".join(f"{x_of(x):.1f},{y_of(y):.1f}" for x, y in zip(s.x, s.y) if math.isfinite(y))
        colour = PALETTE[i % len(PALETTE)]
        parts.append(f'<polyline fill="none" stroke="{colour}" stroke-width="1.5" points="{coords}"/>')
    parts += _legend([s.name for s in series])
    parts.append("</svg>")
    return "\n".join(parts)


def bar_chart(
    title: str, groups: Sequence[tuple[str, Sequence[Bar]]], y_label: str = "", y_max: float | None = None
) -> str:
    """An SVG grouped bar chart; each group is (label, bars), error bars show each bar's spread."""
    names = list(dict.fromkeys(bar.series for _, bars in groups for bar in bars))
    if not names:
        return f"<p>{escape(title)}: no data</p>"
    top = y_max if y_max is not None else max(bar.value + bar.spread for _, bars in groups for bar in bars)
    y_ticks = _nice_ticks(0.0, top)
    plot_w = WIDTH - MARGIN_LEFT - MARGIN_RIGHT
    plot_h = HEIGHT - MARGIN_TOP - MARGIN_BOTTOM

    def y_of(y: float) -> float:
        return MARGIN_TOP + (1 - y / y_ticks[-1]) * plot_h

    parts = _frame(title, y_ticks, y_of, y_label)
    group_w = plot_w / len(groups)
    bar_w = group_w * 0.8 / len(names)
    for g, (label, bars) in enumerate(groups):
        left = MARGIN_LEFT + g * group_w + group_w * 0.1
        for bar in bars:
            i = names.index(bar.series)
            x = left + i * bar_w
            y = y_of(bar.value)
            parts.append(
                f'<rect x="{x:.1f}" y="{y:.1f}" width="{bar_w * 0.9:.1f}" height="{y_of(0) - y:.1f}" '
                f'fill="{PALETTE[i % len(PALETTE)]}"><title>{escape(bar.series)} {escape(label)}: '
                f"{bar.value:.3g} ± {bar.spread:.2g}</title></rect>"
            )
            if bar.spread > 0:
                centre = x + bar_w * 0.45
                lo, hi = y_of(max(bar.value - bar.spread, 0.0)), y_of(bar.value + bar.spread)
                parts.append(f'<line x1="{centre:.1f}" x2="{centre:.1f}" y1="{lo:.1f}" y2="{hi:.1f}" stroke="#222"/>')
        parts.append(
            f'<text x="{left + group_w * 0.4:.1f}" y="{HEIGHT - MARGIN_BOTTOM + 16}" text-anchor="middle" '
            f'font-size="11">{escape(label)}</text>'
        )
    parts += _legend(names)
    parts.append("</svg>")
    return "\n".join(parts)
