"""The path a newcomer takes: init --demo, simulate, decode a scene, all through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from tests.conftest import run_cli


def test_init_demo_sim_and_decode_scene_b(tmp_path: Path) -> None:
    run_cli(["init", "--demo"], tmp_path, check=True)
    assert "data/sim/B/*.mcap" in (tmp_path / "hyperdcm.toml").read_text()
    again = run_cli(["init", "--demo"], tmp_path)
    assert again.returncode == 2 and "--force" in again.stderr

    # before the data exists, the error says how to make it
    missing = run_cli(["run", "decode", "--scene", "B"], tmp_path)
    assert missing.returncode == 2 and "sim generate" in missing.stderr

    gen = run_cli(["sim", "generate", "--out", "data/sim", "--scenes", "B", "--trajectories", "2", "--recordings", "1"], tmp_path, check=True)
    assert "1 written" in gen.stdout
    run_cli(["run", "decode", "--scene", "B"], tmp_path, check=True)

    ls = json.loads(run_cli(["cache", "ls", "--format", "json"], tmp_path, check=True).stdout)
    (entry,) = ls["entries"]
    assert entry["stage"] == "decode" and entry["scene"] == "B" and entry["recording"] == "data/sim/B/rec_00.mcap"
    show = json.loads(run_cli(["cache", "show", entry["key"]], tmp_path, check=True).stdout)
    table = pq.read_table(Path(show["path"]) / show["files"][0]["name"])
    assert table.num_rows == entry["rows"] > 20
    assert set(table.column("trajectory").to_pylist()) == {0, 1}  # two legs, split where the robot stopped
    assert set(table.column("split").to_pylist()) <= {"train", "test"}
    assert show["report"]["counters"]["trajectories"] == 2
    assert show["source"]["digest"] and show["packages"]["pyarrow"]

    dry = run_cli(["run", "decode", "--scene", "B", "--dry-run"], tmp_path, check=True)
    assert "1 HIT, 0 MISS" in dry.stdout
