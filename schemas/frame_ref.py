"""The columns that name one frame in every per-frame artifact: the join keys.

(scene, recording, trajectory, frame) names one frame everywhere: frames,
captions, triples, graphs, embeddings and ball points of one recording join
on them. ``scene`` is the project config's scene id; ``recording`` the first
16 hex digits of the recording's content digest (the same file under two
names is one recording); ``trajectory`` and ``frame`` count from 0.
"""

from __future__ import annotations

from schemas.table import Column, column

FRAME_REF_FIELDS: tuple[Column, ...] = (
    column("scene", "string", "scene id from the project config ([scenes.<id>])"),
    column("recording", "string", "first 16 hex digits of the recording's sha256 content digest"),
    column("trajectory", "int32", "trajectory index within the recording, 0-based, in time order"),
    column("frame", "int32", "frame index within the trajectory, 0-based, in time order"),
)
FRAME_REF_COLUMNS: list[str] = [f.name for f in FRAME_REF_FIELDS]
