"""Config of the ``graph`` stage; every field is part of the entry key but ``quality_warn_above``, which only
decides when the entry is warned about."""

from __future__ import annotations

from pydantic import Field, model_validator

from pipeline.stage import StageConfig, unkeyed
from stages.graph.vocab import DEFAULT_DETERMINERS, DEFAULT_FILLERS, DEFAULT_RELATIONS, DEFAULT_SYNONYMS, RelationVocabulary


class GraphConfig(StageConfig):
    relations: tuple[str, ...] = Field(
        DEFAULT_RELATIONS,
        min_length=1,
        description="Canonical relation types, in order (edge_type = position); the catch-all type comes after them.",
    )
    synonyms: dict[str, str] = Field(
        default_factory=lambda: dict(DEFAULT_SYNONYMS),
        description="Predicate phrase -> canonical relation. Entries whose target is not in `relations` are ignored (and warned about).",
    )
    catch_all: str = Field("other", description="Name of the edge type for predicates found in neither table.")
    drop_unknown: bool = Field(False, description="Drop edges with unknown predicates instead of typing them catch-all (counted either way).")
    fillers: tuple[str, ...] = Field(
        DEFAULT_FILLERS, description="Leading words stripped from a predicate that matches nothing ('is located next to')."
    )
    determiners: tuple[str, ...] = Field(DEFAULT_DETERMINERS, description="Leading words stripped from entity names.")
    entity_aliases: dict[str, str] = Field(
        default_factory=dict, description="Normalised entity name -> node name, e.g. {'couch' = 'sofa'}."
    )
    keep_self_loops: bool = Field(
        True,
        description="Keep triples whose subject and object normalise to the same name: names are category-level, "
        "so 'tree left of tree' is two trees, a self-loop edge of that type (counted as self_loops).",
    )
    dedupe: bool = Field(True, description="Keep one edge per (subject, relation, object) in a frame.")
    # not keyed: it decides a warning, never a row (as the triples stage's own quality_warn_above)
    quality_warn_above: float = unkeyed(
        0.1,
        ge=0.0,
        le=1.0,
        description="Warn (in the manifest and on the run's summary line) when more than this share of the "
        "triples is dropped because its subject or object is empty once normalised (counted as dropped_empty_entity).",
    )

    @model_validator(mode="after")
    def _check_vocabulary(self) -> GraphConfig:
        self.vocabulary()  # raises ValueError on duplicate / empty names
        return self

    def vocabulary(self) -> RelationVocabulary:
        return RelationVocabulary(self.relations, self.synonyms, self.catch_all, self.fillers)
