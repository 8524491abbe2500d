"""Gold units: easy single-relation tasks whose answers QC can check against the relation."""

from __future__ import annotations

from typing import Any, Iterable, Mapping

from paragon_data.catalog import kind_synonyms
from paragon_data.hits.records import Candidate
from paragon_data.instructions import RELATION_PHRASES
from paragon_data.programs import Program

# --- gold checks -------------------------------------------------------------------------------


def _object_words(row: Mapping[str, Any]) -> dict[str, Any]:
    kind = row["kind"]
    return {
        "obj_index": row["obj_index"],
        "kind": kind,
        "colour": row["colour"],
        "size": row["size"],
        "name": row["name"],
        "words": [kind, *kind_synonyms(kind)],
    }


def gold_checks(con, tasks: Iterable[Candidate]) -> dict[str, dict[str, Any]]:
    """What a correct answer to each gold task must name: the target, the relation, the reference."""
    checks = {}
    for c in tasks:
        program = Program.from_json(c.program)
        rows = con.execute(
            "SELECT obj_index, kind, colour, size, name FROM objects WHERE scene_id = ? ORDER BY obj_index",
            [c.scene_id],
        ).fetchall()
        objects = {r[0]: dict(zip(("obj_index", "kind", "colour", "size", "name"), r)) for r in rows}
        clause = program.clauses[0]
        checks[c.task_id] = {
            "target": _object_words(objects[program.target]),
            "relation": clause.relation,
            "relation_words": list(RELATION_PHRASES[clause.relation]),
            "reference": _object_words(objects[clause.refs[0]]),
        }
    return checks
