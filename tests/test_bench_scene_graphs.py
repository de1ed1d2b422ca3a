"""The helpers of benchmarks/bench_scene_graphs.py: signatures, containment depth, the
ground-truth join and the pretrained-R-GCN overrides (hand-made inputs, no generated counts)."""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType

import pyarrow as pa
import pytest

from pipeline.config import parse_override
from tests.conftest import load_benchmark

@pytest.fixture(scope="module")
def bench() -> ModuleType:
    return load_benchmark("bench_scene_graphs")


def _truth(objects: list[tuple[str, str]], relations: list[tuple[str, str, str]]) -> dict:
    return {
        "objects": [{"id": i, "category": c} for i, c in objects],
        "relations": [{"subject": s, "predicate": p, "object": o} for s, p, o in relations],
    }


def test_truth_signature_names_categories_and_room_types(bench: ModuleType) -> None:
    a = _truth(
        [("chair_0", "chair"), ("table_3", "table")],
        [("chair_0", "next to", "table_3"), ("table_3", "in", "office 2"), ("office 2", "part of", "office building")],
    )
    # other instances of the same categories in another room of the same type: the same graph
    b = _truth(
        [("chair_7", "chair"), ("table_1", "table")],
        [("chair_7", "next to", "table_1"), ("table_1", "in", "office"), ("office", "part of", "office building")],
    )
    assert bench.truth_signature(a) == bench.truth_signature(b)
    assert ("table", "in", "office") in bench.truth_signature(a)
    assert ("office", "part of", "office building") in bench.truth_signature(a)
    c = _truth([("chair_0", "chair"), ("table_3", "table")], [("chair_0", "left of", "table_3")])
    assert bench.truth_signature(c) != bench.truth_signature(a)


def test_containment_depth_follows_the_longest_chain_and_cuts_cycles(bench: ModuleType) -> None:
    on, in_, part, left = 5, 7, 8, 0
    row = {
        "nodes": ["plant", "table", "kitchen", "house", "chair"],
        "edge_src": [0, 1, 2, 4, 4],
        "edge_dst": [1, 2, 3, 1, 2],
        "edge_type": [on, in_, part, left, in_],
    }
    assert bench.containment_depth(row, {on, in_, part}) == 3
    cyc = {"nodes": ["crate"], "edge_src": [0], "edge_dst": [0], "edge_type": [on]}
    assert bench.containment_depth(cyc, {on}) == 0
    loop = {"nodes": ["a", "b"], "edge_src": [0, 1], "edge_dst": [1, 0], "edge_type": [on, on]}
    assert bench.containment_depth(loop, {on}) == 1


def test_ground_truth_rows_follow_the_decoded_frames(bench: ModuleType, tmp_path: Path) -> None:
    from mcap_ros2.reader import read_ros2_messages

    from sim.config import SimConfig
    from sim.generate import generate_dataset
    from sim.recorder import TOPIC_GROUND_TRUTH

    cfg = SimConfig(image_width=64, image_height=48, recordings_per_scene=1, trajectories_per_scene=1, leg_min_s=2.0, leg_max_s=3.0, workers=1)
    path = generate_dataset(tmp_path, "E", seed=0, config=cfg)["E"][0]
    stamps = [json.loads(m.ros_msg.data)["stamp_ns"] for m in read_ros2_messages(str(path), topics=[TOPIC_GROUND_TRUTH])]
    assert len(stamps) >= 3
    # decoded frames are a subset, in their own order; a stamp with no record is skipped
    wanted = [stamps[2], stamps[0], -1]
    rows = bench.ground_truth_rows(Path(path), pa.table({"timestamp_ns": pa.array(wanted, pa.int64())}))
    assert [r["stamp_ns"] for r in rows] == wanted[:2]
    assert all(r["scene"] == "E" for r in rows)


def test_pretrain_overrides_write_weights_the_embed_stage_accepts(bench: ModuleType, tmp_path: Path) -> None:
    from stages.embed.config import EmbedConfig
    from stages.embed.stage import GraphEmbedder
    from stages.graph.config import GraphConfig

    relations = GraphConfig().vocabulary().names
    graphs = {
        "A": {"graph": [{"nodes": ["chair", "table", "office"], "edge_src": [0, 1], "edge_dst": [1, 2], "edge_type": [4, 7]}]},
        "B": {"graph": [{"nodes": ["bench", "tree", "lawn"], "edge_src": [0, 1], "edge_dst": [1, 2], "edge_type": [2, 7]}]},
        "D": {"graph": [{"nodes": ["car", "road"], "edge_src": [0], "edge_dst": [1], "edge_type": [7]}]},
    }
    overrides = bench.pretrain_overrides(tmp_path, "hierarchical", graphs, relations, "AB")
    settings = {parse_override(o)[0][-1]: parse_override(o)[1] for o in overrides}
    assert Path(settings["weights_path"]).is_file()
    assert "AB" in Path(settings["weights_path"]).name  # the file says which scenes trained it
    # the same graphs name the same file, which a rerun reuses instead of training again
    mtime = Path(settings["weights_path"]).stat().st_mtime_ns
    assert bench.pretrain_overrides(tmp_path, "hierarchical", graphs, relations, "AB") == overrides
    assert Path(settings["weights_path"]).stat().st_mtime_ns == mtime
    # other training graphs, another file
    assert bench.pretrain_overrides(tmp_path, "hierarchical", graphs, relations, "ABD") != overrides
    cfg = EmbedConfig(weights_path=settings["weights_path"], weights_sha256=settings["weights_sha256"])
    table = pa.table({k: [graphs["D"]["graph"][0][k]] for k in ("nodes", "edge_src", "edge_dst", "edge_type")})
    z = GraphEmbedder(cfg, relations).embed(table)  # loads: digest, relations and shape match
    assert z.shape == (1, cfg.dim) and float(abs(z).sum()) > 0
