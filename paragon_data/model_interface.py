"""What the model package (``paragon``) may use of the data side: the one contract between them.

``paragon`` imports ``paragon_data`` only through this module (a test reads every import of the
model package), so what the model depends on is this list, documented in
docs/model-interface.md, "What the model reads of paragon_data". Each name stays defined where
it lives (the relations' predicates and the success rule have one definition, which the
generator, QC and the model's factors and metrics share); this module only names them.

- the workspace: :class:`Workspace` (its database and folders), :class:`WorkspaceError`,
  ``table_exists`` and the atomic writes the feature cache and predictions use;
- the images: ``image_store`` (where a workspace's images are, ``paragon_data.storage``) and
  ``decode_image``;
- the camera: :class:`Camera` (footprints from pixel boxes, what a robot would estimate) and
  ``TABLE_TOP_Z``;
- the relations: ``RELATIONS`` (class ids of the relation head), their margins
  (``pair_margin``, ``between_margin``, ``arity``), :class:`Frame` / :class:`Layout` and
  ``COLLISION_CLEARANCE`` (the free-space factor's gap, the one success demands);
- programs and success: :class:`Program`, ``holds``, ``success``, ``repeat_scores`` and ``METRICS``;
- the instruction grammar: ``TEMPLATE_SOURCE``, :class:`ObjectWords`, ``RELATION_PHRASES``,
  ``describe`` and ``copies_of`` (how the generator names a reference, for phrase supervision);
- ``held_out_colours`` (the colour split of the evaluation's comp* groups);
- the cluster: ``check_backend``, ``ray_session`` and ``RETRIES`` (evaluation on Ray);
- ``__version__``, recorded in checkpoints.
"""

from __future__ import annotations

from paragon_data import __version__
from paragon_data.camera import TABLE_TOP_Z, Camera
from paragon_data.catalog import held_out_colours
from paragon_data.cluster import RETRIES, check_backend, ray_session
from paragon_data.instructions import RELATION_PHRASES, ObjectWords, copies_of, describe
from paragon_data.instructions import SOURCE as TEMPLATE_SOURCE
from paragon_data.programs import METRICS, Program, holds, repeat_scores, success
from paragon_data.relations import COLLISION_CLEARANCE, RELATIONS, Frame, Layout, arity, between_margin, pair_margin
from paragon_data.render import decode_image
from paragon_data.storage import image_store
from paragon_data.workspace import Workspace, WorkspaceError, atomic_write_bytes, atomic_write_text, table_exists

__all__ = [
    "COLLISION_CLEARANCE",
    "METRICS",
    "RELATIONS",
    "RELATION_PHRASES",
    "RETRIES",
    "TABLE_TOP_Z",
    "TEMPLATE_SOURCE",
    "Camera",
    "Frame",
    "Layout",
    "ObjectWords",
    "Program",
    "Workspace",
    "WorkspaceError",
    "__version__",
    "arity",
    "atomic_write_bytes",
    "atomic_write_text",
    "between_margin",
    "check_backend",
    "copies_of",
    "decode_image",
    "describe",
    "held_out_colours",
    "holds",
    "image_store",
    "pair_margin",
    "ray_session",
    "repeat_scores",
    "success",
    "table_exists",
]
