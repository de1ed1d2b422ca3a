"""One row per frame of a scene: the frames artifact joined with every other per-frame artifact.

Columns: the frames artifact's own (scene, recording, trajectory, frame,
timestamp_ns, image, x, y, yaw, split, ...) unprefixed, then each other
stage's columns as ``<stage>_<column>`` (``caption`` and ``triples`` keep
their names), joined on (scene, recording, trajectory, frame). Field metadata
(descriptions, units, edge_type's relation names) comes along.
"""

from __future__ import annotations

from collections.abc import Iterator

import pyarrow as pa

from pipeline.current import SceneEntries
from pipeline.errors import MissingArtifactsError, StageError
from schemas.frame_ref import FRAME_REF_COLUMNS

FRAMES_STAGE = "decode"


def export_name(stage: str, column: str) -> str:
    return column if column == stage else f"{stage}_{column}"


def joinable_stages(entries: SceneEntries) -> list[str]:
    """The complete stages (besides decode) whose rows name frames, in the registry's order."""
    out = []
    for stage, built in entries.built.items():
        if stage == FRAMES_STAGE or not entries.complete(stage):
            continue
        names = built[0].manifest.get("schema", {}).get("columns", {})
        if all(c in names for c in FRAME_REF_COLUMNS):
            out.append(stage)
    return out


def require_frames(entries: SceneEntries) -> list:  # type: ignore[type-arg]
    if not entries.complete(FRAMES_STAGE):
        missing = entries.missing.get(FRAMES_STAGE, [])
        raise MissingArtifactsError(
            f"scene {entries.scene}: decode is not built for the current config"
            + (f" ({len(missing)} recording(s), e.g. {missing[0]})" if missing else "")
            + f"; run `hyperdcm-pipe run decode --scene {entries.scene}` (with the same --set overrides) first"
        )
    return entries.built[FRAMES_STAGE]


def _refs(table: pa.Table) -> list[tuple]:  # type: ignore[type-arg]
    return list(zip(*(table.column(c).to_pylist() for c in FRAME_REF_COLUMNS)))


def recording_tables(entries: SceneEntries, stages: list[str]) -> Iterator[pa.Table]:
    """The joined table of each recording, in the scene's recording order."""
    frames = require_frames(entries)
    for i, frame_entry in enumerate(frames):
        table = frame_entry.read()
        index = {ref: row for row, ref in enumerate(_refs(table))}
        for stage in stages:
            other = entries.built[stage][i].read()
            refs = _refs(other)
            unknown = [r for r in refs if r not in index]
            if unknown or len(refs) != table.num_rows:
                raise StageError(
                    f"scene {entries.scene}: {stage} entry {entries.built[stage][i].key[:12]} does not name the same frames "
                    f"as decode entry {frame_entry.key[:12]} ({other.num_rows} rows vs {table.num_rows}); "
                    "run `hyperdcm-pipe cache verify` and rebuild"
                )
            order = [0] * table.num_rows
            for row, ref in enumerate(refs):
                order[index[ref]] = row
            aligned = other.take(pa.array(order, pa.int64()))
            for j, f in enumerate(other.schema):
                if f.name in FRAME_REF_COLUMNS:
                    continue
                table = table.append_column(f.with_name(export_name(stage, f.name)), aligned.column(j))
        yield table.replace_schema_metadata(None)


def scene_table(entries: SceneEntries, stages: list[str]) -> pa.Table:
    tables = list(recording_tables(entries, stages))
    try:
        return pa.concat_tables(tables)
    except pa.ArrowInvalid as exc:  # e.g. vector widths that differ between recordings (per-recording dims)
        raise StageError(f"scene {entries.scene}: its recordings' artifacts do not share one schema ({exc})") from None
