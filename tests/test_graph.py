"""The graph stage: entity and predicate normalisation, typed edges, counts, keys."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import pyarrow as pa
import pytest
from pydantic import ValidationError

from pipeline.keys import entry_key
from pipeline.stage import Stage, StageConfig, StageContext, Unit
from schemas.graphs import GRAPHS
from schemas.triples import TRIPLES
from stages.graph.config import GraphConfig
from stages.graph.stage import GraphStage
from stages.graph.vocab import RelationVocabulary, normalize_entity


class MemoryInput:
    """An upstream entry held in memory: what a stage's ``ctx.inputs[name]`` offers."""

    def __init__(self, table: pa.Table, stats: Mapping[str, Any] | None = None, key: str = "test") -> None:
        self.table, self.stats, self.key = table, dict(stats or {}), key

    @property
    def num_rows(self) -> int:
        return self.table.num_rows

    def read(self, columns: list[str] | None = None) -> pa.Table:
        return self.table.select(columns) if columns else self.table

    def iter_batches(self, columns: list[str] | None = None, batch_size: int = 1024) -> Iterator[pa.RecordBatch]:
        yield from self.read(columns).to_batches(max_chunksize=batch_size)


def run_stage(stage: Stage, config: StageConfig, **inputs: MemoryInput) -> tuple[pa.Table, Any]:
    """Run ``stage`` like the runner does (minus the store); returns (rows, report)."""
    ctx = StageContext(config=config, unit=Unit("A", "rec"), inputs=inputs)
    batches = list(stage.run(ctx))
    table = pa.Table.from_batches(batches, schema=stage.output.arrow) if batches else stage.output.arrow.empty_table()
    return table.cast(stage.output.arrow), ctx.report


def triples_table(frames: list[list[tuple[str, str, str]]], parsed: list[bool] | None = None) -> pa.Table:
    rows = [
        {
            "scene": "A",
            "recording": "rec",
            "trajectory": 0,
            "frame": i,
            "triples": [{"subject": s, "predicate": p, "object": o} for s, p, o in ts],
            "parsed": True if parsed is None else parsed[i],
        }
        for i, ts in enumerate(frames)
    ]
    return pa.Table.from_pylist(rows, schema=TRIPLES.arrow)


def test_entity_normalisation() -> None:
    assert normalize_entity("The  Red-Chair.") == "red chair"
    assert normalize_entity("a TABLE") == "table"
    assert normalize_entity("  the the lamp ") == "lamp"
    assert normalize_entity("Ｃｈａｉｒ") == "chair"  # NFKC full-width
    assert normalize_entity("the") == ""
    assert normalize_entity("couch", aliases={"couch": "sofa"}) == "sofa"


def test_predicate_vocabulary() -> None:
    v = RelationVocabulary()
    assert v.names == ["left of", "right of", "in front of", "behind", "next to", "on", "near", "in", "part of", "other"]
    expect = {
        "left of": 0, "Left Of": 0, "to the left of": 0, "is to the left of": 0, "is located to the left of": 0,
        "right of": 1, "on the right side of": 1,
        "in front of": 2, "in-front-of": 2, "ahead of": 2,
        "behind": 3, "in back of": 3, "is just behind": 3,
        "next to": 4, "beside": 4, "right next to": 4, "is located next to": 4,
        "on": 5, "on top of": 5, "sits on": 5, "is on": 5,
        "near": 6, "close to": 6, "is near": 6,
        "in": 7, "inside": 7, "is located in": 7, "within": 7,
        "part of": 8, "is part of": 8, "belongs to": 8,
    }
    for pred, idx in expect.items():
        assert v.lookup(pred) == idx, pred
    for unknown in ("painted by", "is", "holding", "", "under"):
        assert v.lookup(unknown) is None
        assert v.index(unknown) == 9
    custom = RelationVocabulary(["on", "under"], {"beneath": "under", "below": "under", "left of": "left"}, "misc")
    assert custom.names == ["on", "under", "misc"]
    assert custom.index("is beneath") == 1 and custom.index("left of") == 2  # a synonym of a missing relation is ignored


def test_graph_stage_builds_typed_edges_and_counts() -> None:
    frames = [
        [
            ("The chair", "left of", "a table"),
            ("lamp", "on top of", "Table"),
            ("chair", "to the left of", "the table"),  # same edge again: deduplicated
            ("lamp", "painted by", "chair"),  # unknown predicate: catch-all
            ("chair", "next to", "chair"),  # two chairs: a self-loop, kept by default
            ("", "near", "lamp"),  # empty entity: dropped
        ],
        [],  # no triples: empty graph
        [("tree", "behind", "bench")],
        [],
    ]
    table, report = run_stage(GraphStage(), GraphConfig(), triples=MemoryInput(triples_table(frames, [True, True, True, False])))
    assert table.schema.equals(GRAPHS.arrow)
    rows = table.to_pylist()
    assert [r["frame"] for r in rows] == [0, 1, 2, 3]
    r0 = rows[0]
    assert r0["nodes"] == ["chair", "table", "lamp"]
    assert list(zip(r0["edge_src"], r0["edge_dst"], r0["edge_type"])) == [(0, 1, 0), (2, 1, 5), (2, 0, 9), (0, 0, 4)]
    assert (r0["num_nodes"], r0["num_edges"], r0["num_unknown"]) == (3, 4, 1)
    assert rows[1]["nodes"] == [] and rows[1]["num_nodes"] == 0 and rows[1]["edge_type"] == []
    assert list(zip(rows[2]["edge_src"], rows[2]["edge_dst"], rows[2]["edge_type"])) == [(0, 1, 3)]
    c = report.counters
    assert c["frames"] == 4 and c["triples"] == 7 and c["edges"] == 5 and c["nodes"] == 5
    assert c["empty_graphs"] == 2 and c["unparsed_frames"] == 1
    assert c["unknown_predicates"] == 1 and c["dropped_duplicate"] == 1
    assert c["self_loops"] == 1 and c["dropped_self_loop"] == 0 and c["dropped_empty_entity"] == 1
    assert report.info["relations"][-1] == "other" and report.info["catch_all_index"] == 9
    assert report.info["unknown_top"] == {"painted by": 1}
    assert report.info["edges_per_type"]["left of"] == 1 and report.info["edges_per_type"]["other"] == 1


def test_graph_options_and_warnings() -> None:
    frames = [[("box", "painted by", "cup"), ("box", "on", "box"), ("box", "on", "cup"), ("box", "on", "cup"), ("cup", "glued to", "pen")]]
    cfg = GraphConfig(drop_unknown=True, keep_self_loops=False, dedupe=False, relations=("on",))
    table, report = run_stage(GraphStage(), cfg, triples=MemoryInput(triples_table(frames)))
    r = table.to_pylist()[0]
    assert r["nodes"] == ["box", "cup"]  # "pen" only appeared in a dropped edge
    assert list(zip(r["edge_src"], r["edge_dst"], r["edge_type"])) == [(0, 1, 0), (0, 1, 0)]
    assert report.counters["dropped_self_loop"] == 1
    assert r["num_unknown"] == 2 and report.counters["unknown_predicates"] == 2
    assert report.info["relations"] == ["on", "other"]
    # most default synonyms now point at missing relations: said once; 2 of 5 predicates unknown: warned
    assert any("synonyms point at no configured relation" in w for w in report.warnings)
    assert any("40% of predicates are unknown" in w for w in report.warnings)


def test_vocabulary_is_validated_and_part_of_the_key() -> None:
    with pytest.raises(ValidationError, match="relations must be distinct"):
        GraphConfig(relations=("on", "On"))
    with pytest.raises(ValidationError, match="catch_all 'near' must be a new"):
        GraphConfig(catch_all="near")
    with pytest.raises(ValidationError, match="relations\n.*at least 1 item"):
        GraphConfig(relations=())

    def key(cfg: GraphConfig) -> str:
        return entry_key(stage="graph", code_version=GraphStage.version, config=cfg.model_dump(mode="json"),
                         schema_version=GRAPHS.version, input_keys={"triples": "t"})

    base = key(GraphConfig())
    assert key(GraphConfig()) == base
    assert key(GraphConfig(relations=("left of", "right of", "in front of", "behind", "next to", "on"))) != base
    assert key(GraphConfig(synonyms={"beside": "next to"})) != base
    assert key(GraphConfig(catch_all="misc")) != base
    # TOML lists validate to the same config (and key) as tuples
    assert key(GraphConfig.model_validate({"relations": list(GraphConfig().relations)})) == base


def test_accented_and_non_latin_entities_are_nodes_not_dropped_or_mangled() -> None:
    # an ASCII-only normaliser made "café" the node "caf" (another node than "cafe") and dropped "стул" and "椅子"
    frames = [[("Café", "left of", "cafe"), ("стул", "on", "стол"), ("椅子", "next to", "桌子"), ("कुर्सी", "near", "Ｃｈａｉｒ")]]
    table, report = run_stage(GraphStage(), GraphConfig(), triples=MemoryInput(triples_table(frames)))
    row = table.to_pylist()[0]
    assert row["nodes"] == ["cafe", "стул", "стол", "椅子", "桌子", "कुर्सी", "chair"]
    assert row["num_edges"] == len(frames[0]) and report.counters["dropped_empty_entity"] == 0
    assert report.counters["self_loops"] == 1  # "Café" and "cafe" are one category
    assert normalize_entity("The Façade") == "facade" and normalize_entity("…") == ""
