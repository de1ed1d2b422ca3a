"""The graph stage warns, loudly and counted, when many triples are dropped for an empty subject or object."""

from __future__ import annotations

from stages.graph.config import GraphConfig
from stages.graph.stage import GraphStage
from tests.test_graph import MemoryInput, run_stage, triples_table

#: 3 of 5 triples name nothing once normalised ("the", "", "...")
FRAMES = [
    [("the", "left of", "table"), ("chair", "on", "table")],
    [("", "near", "lamp"), ("lamp", "near", "...")],
    [("tree", "behind", "bench")],
]


def test_many_dropped_triples_are_a_counted_warning() -> None:
    _, report = run_stage(GraphStage(), GraphConfig(), triples=MemoryInput(triples_table(FRAMES)))
    assert report.counters["dropped_empty_entity"] == 3 and report.counters["triples"] == 5
    assert report.counters["many_empty_entities"] == 1
    (warning,) = [w for w in report.warnings if "empty once normalised" in w]
    assert "3 of 5 (60%)" in warning and "quality_warn_above = 0.1" in warning and "stages.graph.determiners" in warning
    assert report.info["quality"] == {"empty_entity_fraction": 0.6, "warn_above": 0.1}


def test_the_warning_changes_neither_rows_nor_key() -> None:
    loud, _ = run_stage(GraphStage(), GraphConfig(), triples=MemoryInput(triples_table(FRAMES)))
    quiet_cfg = GraphConfig(quality_warn_above=1.0)
    quiet, report = run_stage(GraphStage(), quiet_cfg, triples=MemoryInput(triples_table(FRAMES)))
    assert loud.equals(quiet)
    assert "many_empty_entities" not in report.counters and not any("normalised" in w for w in report.warnings)
    assert quiet_cfg.keyed_dump() == GraphConfig().keyed_dump()  # graph keys stay what they were


def test_a_few_dropped_triples_are_only_counted() -> None:
    frames = [[("chair", "on", "table")] * 9 + [("the", "near", "lamp")]]  # 1 of 10: at the limit, not above
    _, report = run_stage(GraphStage(), GraphConfig(dedupe=False), triples=MemoryInput(triples_table(frames)))
    assert report.counters["dropped_empty_entity"] == 1
    assert "many_empty_entities" not in report.counters and not report.warnings


def test_the_scene_summary_line_names_the_share() -> None:
    _, report = run_stage(GraphStage(), GraphConfig(), triples=MemoryInput(triples_table(FRAMES)))
    line = GraphStage.scene_summary([report.as_dict()])
    assert line is not None and "3 of 5 (60%) triples dropped" in line
    old = report.as_dict()
    del old["info"]["quality"]  # an entry made before the share was recorded
    assert GraphStage.scene_summary([old]) is None


def test_a_share_of_nothing_is_recorded_as_not_measured() -> None:
    """0 triples: unknown_predicate_fraction over them was stored as 0.0, a clean number that measured nothing."""
    from stages.llm_client.quality_shares import QualityShares, Share

    shares = QualityShares("triples", (Share("unknown_predicates", "triples", "unknown_predicate_fraction", "triples outside the vocabulary"),), "fix")
    info: dict = {}  # type: ignore[type-arg]
    assert shares.record(info, {"triples": 0, "unknown_predicates": 0}, 0.1) == []
    assert info["quality"] == {"unknown_predicate_fraction": None, "warn_above": 0.1}
    shares.record(info, {"triples": 8, "unknown_predicates": 2}, 0.1)
    assert info["quality"]["unknown_predicate_fraction"] == 0.25
