"""The concrete stages and the names that run them.

Classes are referenced by "module:Class" so that nothing here imports a
stage's dependencies until that stage is used.
"""

from __future__ import annotations

from pipeline.registry import StageRegistry

STAGE_SPECS: dict[str, str] = {
    "decode": "stages.decode.stage:DecodeStage",
    "caption": "stages.caption.stage:CaptionStage",
    "triples": "stages.triples.stage:TriplesStage",
    "graph": "stages.graph.stage:GraphStage",
    "embed": "stages.embed.stage:EmbedStage",
    "project": "stages.project.stage:ProjectStage",
    "visfeat": "stages.visfeat.stage:VisfeatStage",
}

# Names users type that mean several stages: `hyperdcm-pipe run extract`.
TARGETS: dict[str, tuple[str, ...]] = {
    "extract": ("project", "visfeat"),
}


def default_registry() -> StageRegistry:
    return StageRegistry(specs=dict(STAGE_SPECS), targets=dict(TARGETS))
