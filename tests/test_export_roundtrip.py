"""Exports read back against the store: the same frames, in the same order, with the same bytes and poses."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.conftest import run_cli

OTHER = "decode.rate_hz=2"  # a second configuration whose decode entry only `--set` reaches


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Scene B (one recording, two trajectories) decoded under two configurations."""
    root = tmp_path_factory.mktemp("roundtrip_demo")
    run_cli(["init", "--demo"], root, check=True)
    toml = root / "hyperdcm.toml"
    # scene B only, so that `cache gc` can plan every scene of the project
    text = toml.read_text()
    for other in "ACDE":
        text = text.replace(f'[scenes.{other}]\nrecordings = ["data/sim/{other}/*.mcap"]\n', "")
    assert "[scenes.A]" not in text
    toml.write_text(text)
    run_cli(["sim", "generate", "--out", "data/sim", "--scenes", "B", "--trajectories", "2", "--recordings", "1"], root, check=True)
    run_cli(["run", "decode", "--scene", "B"], root, check=True)
    run_cli(["run", "decode", "--scene", "B", "--set", OTHER], root, check=True)
    return root


@pytest.fixture(autouse=True)
def _hf_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    datasets = pytest.importorskip("datasets")
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", tmp_path / "hf-cache")


def _decode_table(root: Path, *extra: str) -> pa.Table:
    """The current decode entry's rows, read through the store (hash-checked)."""
    from pipeline.store import ArtifactStore

    out = run_cli(["cache", "ls", "--current", "--scene", "B", "--stage", "decode", "--format", "json", *extra], root, check=True)
    (entry,) = json.loads(out.stdout)["entries"]
    return ArtifactStore(root / "artifacts").find(entry["key"]).read()


def test_parquet_and_hf_exports_hold_the_stores_frames_in_its_order(demo: Path, tmp_path: Path) -> None:
    import datasets

    store = _decode_table(demo)
    run_cli(["export", "--scene", "B", "--format", "parquet", "--out", str(tmp_path / "pq")], demo, check=True)
    back = pq.read_table(tmp_path / "pq" / "data")
    assert back.num_rows == store.num_rows
    for col in ("recording", "trajectory", "frame", "timestamp_ns", "image", "x", "y", "yaw"):
        assert back.column(col).to_pylist() == store.column(col).to_pylist(), col

    run_cli(["export", "--scene", "B", "--format", "hf", "--out", str(tmp_path / "hf")], demo, check=True)
    ds = datasets.load_from_disk(str(tmp_path / "hf")).cast_column("image", datasets.Image(decode=False))
    assert ds.num_rows == store.num_rows
    assert [r["bytes"] for r in ds["image"]] == store.column("image").to_pylist()
    assert ds["frame"] == store.column("frame").to_pylist() and ds["x"] == store.column("x").to_pylist()


def test_a_lerobot_export_holds_the_stores_frames_poses_and_rate(demo: Path, tmp_path: Path) -> None:
    store = _decode_table(demo)
    out = tmp_path / "lr"
    run_cli(["export", "--scene", "B", "--format", "lerobot", "--out", str(out)], demo, check=True)
    info = json.loads((out / "meta" / "info.json").read_text())
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert info["total_frames"] == data.num_rows == store.num_rows
    assert info["fps"] == 4  # decode's rate_hz
    images = data.column("observation.images.front").combine_chunks()
    assert images.field("bytes").to_pylist() == store.column("image").to_pylist()
    state = np.array(data.column("observation.state").to_pylist(), dtype=np.float32)
    want = np.stack([store.column(c).to_numpy() for c in ("x", "y", "yaw")], axis=1).astype(np.float32)
    assert np.array_equal(state, want)
    # one episode per trajectory, frames numbered from 0 in the store's order, rows ranges that tile the data
    trajectories = store.column("trajectory").to_pylist()
    assert info["total_episodes"] == episodes.num_rows == len(set(trajectories))
    assert episodes.column("length").to_pylist() == [trajectories.count(t) for t in dict.fromkeys(trajectories)]
    starts, ends = episodes.column("dataset_from_index").to_pylist(), episodes.column("dataset_to_index").to_pylist()
    assert starts[0] == 0 and ends[-1] == data.num_rows and starts[1:] == ends[:-1]
    ep = data.column("episode_index").to_pylist()
    fi = data.column("frame_index").to_pylist()
    for e, (a, b) in enumerate(zip(starts, ends)):
        assert ep[a:b] == [e] * (b - a) and fi[a:b] == list(range(b - a))
    ts = data.column("timestamp").to_numpy()
    assert all(np.all(np.diff(ts[a:b]) > 0) for a, b in zip(starts, ends))
    for key, feature in info["features"].items():
        assert key in data.column_names, key
        if feature["dtype"] == "float32" and feature["shape"] != [1]:
            assert data.schema.field(key).type.list_size == feature["shape"][0]


def test_gc_under_another_config_while_an_export_reads_keeps_what_it_reads(demo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`cache gc` (the project's own config) runs while `export --set` reads entries only that --set reaches: they stay."""
    from typer.testing import CliRunner

    import exporting.parquet
    from cli.app import app
    from tests.conftest import CLI, cli_env

    want = _decode_table(demo, "--set", OTHER)
    real = exporting.parquet.write_parquet
    gc_out: list[str] = []

    def gc_then_write(entries, stages, out):  # type: ignore[no-untyped-def]
        gc = subprocess.run([*CLI, "cache", "gc", "--grace", "0", "--yes"], cwd=demo, env=cli_env(), capture_output=True, text=True, timeout=120)
        gc_out.append(gc.stdout + gc.stderr)
        return real(entries, stages, out)

    monkeypatch.chdir(demo)
    monkeypatch.setattr(exporting.parquet, "write_parquet", gc_then_write)
    result = CliRunner().invoke(app, ["export", "--scene", "B", "--format", "parquet", "--set", OTHER, "--out", str(tmp_path / "pq")])
    assert gc_out, "the export never wrote"
    assert result.exit_code == 0, (result.output, gc_out)
    assert "1 unreachable ones kept" in gc_out[0], gc_out[0]
    assert pq.read_table(tmp_path / "pq" / "data").column("image").to_pylist() == want.column("image").to_pylist()
    # the lease went with the export: the next gc removes the other config's entry
    gc = run_cli(["cache", "gc", "--grace", "0", "--yes"], demo, check=True)
    assert "1 entries" in gc.stdout, gc.stdout


def test_an_export_killed_between_its_two_renames_loses_neither_export(tmp_path: Path) -> None:
    """Killed after moving the earlier export aside and before moving the new one in: no --out, two hidden
    siblings, which the next export deleted both of. Now the finished one is put on --out first."""
    import socket

    from exporting.output import RECEIPT, discard, prepare

    # a pid that no longer runs; waited for through its Popen, since subprocess reaps a dropped Popen's child
    # when the next one starts, and an os.waitpid of our own then raised ChildProcessError
    done = subprocess.Popen(["true"])
    done.wait()
    dead_pid = done.pid
    out = tmp_path / "export"
    tag = f"{socket.gethostname()}-{dead_pid}-0000abcd"
    earlier, finished = tmp_path / f".export.old-{tag}", tmp_path / f".export.partial-{tag}"
    for folder, fmt in ((earlier, "lerobot"), (finished, "hf")):
        folder.mkdir()
        (folder / RECEIPT).write_text(json.dumps({"format": fmt}))
    staging = prepare(out, force=True)
    assert json.loads((out / RECEIPT).read_text())["format"] == "hf"  # the finished export, on --out
    assert not earlier.exists() and not finished.exists()
    discard(staging)  # this export then fails: the finished one stays
    assert json.loads((out / RECEIPT).read_text())["format"] == "hf"
    # killed before the new one was whole: the earlier export goes back
    out2 = tmp_path / "again"
    (tmp_path / f".again.old-{tag}").mkdir()
    (tmp_path / f".again.old-{tag}" / RECEIPT).write_text(json.dumps({"format": "lerobot"}))
    (tmp_path / f".again.partial-{tag}").mkdir()  # no receipt: not whole
    discard(prepare(out2, force=True))
    assert json.loads((out2 / RECEIPT).read_text())["format"] == "lerobot"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".again.")) == []
