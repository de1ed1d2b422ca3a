"""Artifacts read correctly anywhere: entry data folders and `export` in pandas, polars, pyarrow, duckdb, HF datasets;
two configurations in one store stay apart; the LeRobot export against the documented v3.0 layout, and decoded back."""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.conftest import REPO, run_cli

HALF = "project.scale=0.5"


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Scene B of the demo (one recording, two trajectories) through `project`, under two project configs."""
    root = tmp_path_factory.mktemp("export_demo")
    run_cli(["init", "--demo"], root, check=True)
    run_cli(["sim", "generate", "--out", "data/sim", "--scenes", "B", "--trajectories", "2", "--recordings", "1"], root, check=True)
    run_cli(["run", "project", "--scene", "B"], root, check=True)
    run_cli(["run", "project", "--scene", "B", "--set", HALF], root, check=True)
    return root


@pytest.fixture(autouse=True)
def _hf_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import datasets

    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", tmp_path / "hf-cache")


def _current(root: Path, *extra: str) -> list[dict]:  # type: ignore[type-arg]
    out = run_cli(["cache", "ls", "--current", "--scene", "B", "--format", "json", *extra], root, check=True).stdout
    return json.loads(out)["entries"]


def _frames_rows(root: Path) -> int:
    (decode,) = [e for e in _current(root) if e["stage"] == "decode"]
    return int(decode["rows"])


def _read_everywhere(folder: Path, rows: int, vector: str) -> None:
    """The folder as one dataset in each library: every row, the scene column, a fixed-width vector."""
    import datasets
    import duckdb
    import pandas as pd
    import polars as pl

    table = pq.read_table(folder)
    assert table.num_rows == rows and set(table.column("scene").to_pylist()) == {"B"}
    assert pa.types.is_fixed_size_list(table.schema.field(vector).type) and table.schema.field(vector).type.list_size == 128
    assert len(pd.read_parquet(folder)) == rows
    pl_df = pl.read_parquet(folder)
    assert pl_df.height == rows and pl_df.schema[vector] == pl.Array(pl.Float32, 128)
    n, width = duckdb.sql(f"SELECT count(*), max(len({vector})) FROM '{folder}/*.parquet' WHERE scene = 'B'").fetchall()[0]
    assert (n, width) == (rows, 128)
    ds = datasets.load_dataset("parquet", data_dir=str(folder), split="train")
    assert ds.num_rows == rows and ds.features[vector].length == 128


def test_entry_data_folder_reads_as_a_dataset_in_every_library(demo: Path) -> None:
    rows = _frames_rows(demo)
    (project,) = [e for e in _current(demo) if e["stage"] == "project"]
    assert project["data"] == project["path"] + "/data" and project["rows"] == rows > 20
    _read_everywhere(Path(project["data"]), rows, "ball")
    schema = pq.read_schema(next(Path(project["data"]).glob("*.parquet")))
    assert schema.field("radius").metadata[b"description"].startswith(b"hyperbolic distance")
    (graph,) = [e for e in _current(demo) if e["stage"] == "graph"]
    relations = json.loads(pq.read_schema(next(Path(graph["data"]).glob("*.parquet"))).field("edge_type").metadata[b"relations"])
    assert relations[-1] == "other" and "left of" in relations  # edge_type i means relations[i]
    decode_schema = pq.read_schema(next(Path(next(e for e in _current(demo) if e["stage"] == "decode")["data"]).glob("*.parquet")))
    assert decode_schema.field("yaw").metadata[b"unit"] == b"rad" and decode_schema.field("x").metadata[b"unit"] == b"m"


def test_current_paths_and_export_keep_two_configurations_apart(demo: Path, tmp_path: Path) -> None:
    rows = _frames_rows(demo)
    every = [p for p in (demo / "artifacts" / "project").glob("*/*/data")]
    assert len(every) == 2 and pq.read_table(every[0]).num_rows + pq.read_table(every[1]).num_rows == 2 * rows  # the glob mixes
    plain = run_cli(["cache", "ls", "--current", "--paths", "--scene", "B", "--stage", "project"], demo, check=True).stdout.split()
    half = run_cli(["cache", "ls", "--current", "--paths", "--scene", "B", "--stage", "project", "--set", HALF], demo, check=True).stdout.split()
    assert len(plain) == len(half) == 1 and plain != half and {Path(plain[0]), Path(half[0])} == set(every)

    balls = {}
    for name, extra in (("plain", []), ("half", ["--set", HALF])):
        out = tmp_path / name
        run_cli(["export", "--scene", "B", "--format", "parquet", "--out", str(out), *extra], demo, check=True)
        table = pq.read_table(out / "data")
        assert table.num_rows == rows and set(table.column("scene").to_pylist()) == {"B"}
        receipt = json.loads((out / "export.json").read_text())
        current = {e["stage"]: e["key"] for e in _current(demo, *extra)}
        assert {s: [x["key"] for x in v] for s, v in receipt["stages"].items()} == {s: [k] for s, k in current.items()}
        balls[name] = np.stack(table.column("project_ball").to_numpy(zero_copy_only=False))
    assert not np.allclose(balls["plain"], balls["half"])
    assert np.linalg.norm(balls["half"], axis=1).mean() < np.linalg.norm(balls["plain"], axis=1).mean()  # s = 0.5 lies nearer 0


def test_export_reads_in_every_library(demo: Path, tmp_path: Path) -> None:
    import datasets
    from PIL import Image

    rows = _frames_rows(demo)
    run_cli(["export", "--scene", "B", "--format", "parquet", "--out", str(tmp_path / "pq")], demo, check=True)
    _read_everywhere(tmp_path / "pq" / "data", rows, "project_ball")
    table = pq.read_table(tmp_path / "pq" / "data")
    assert {"caption", "triples", "graph_edge_type", "embed_z", "project_ball", "x", "y", "yaw"} <= set(table.column_names)

    run_cli(["export", "--scene", "B", "--format", "hf", "--out", str(tmp_path / "hf")], demo, check=True)
    ds = datasets.load_from_disk(str(tmp_path / "hf"))
    assert ds.num_rows == rows and isinstance(ds.features["image"], datasets.Image)
    assert isinstance(ds[0]["image"], Image.Image) and ds[0]["image"].size == (table.column("width")[0].as_py(), table.column("height")[0].as_py())
    assert ds[3]["caption"] == table.column("caption")[3].as_py()
    again = run_cli(["export", "--scene", "B", "--format", "hf", "--out", str(tmp_path / "hf")], demo)
    assert again.returncode == 2 and "--force" in again.stderr


def test_lerobot_export_matches_the_v3_layout_and_the_frames(demo: Path, tmp_path: Path) -> None:
    import datasets
    import pandas as pd

    out = tmp_path / "lr"
    run_cli(["export", "--scene", "B", "--format", "lerobot", "--out", str(out), "--waypoints", "2"], demo, check=True)
    info = json.loads((out / "meta" / "info.json").read_text())
    for key, kind in {"codebase_version": str, "fps": (int, float), "features": dict, "total_episodes": int, "total_frames": int,
                      "total_tasks": int, "chunks_size": int, "data_path": str, "splits": dict}.items():
        assert isinstance(info[key], kind), key
    assert info["codebase_version"] == "v3.0" and info["fps"] == 4 and "video_path" in info
    for name, feat in info["features"].items():
        assert set(feat) >= {"dtype", "shape", "names"} and all(isinstance(d, int) for d in feat["shape"]), name
    cam = info["features"]["observation.images.front"]
    assert cam["dtype"] == "image" and cam["names"] == ["height", "width", "channel"] and cam["shape"][2] == 3
    assert info["features"]["observation.state"]["names"] == ["x", "y", "yaw"] and info["features"]["action"]["shape"] == [6]

    data_file = out / info["data_path"].format(chunk_index=0, file_index=0)
    assert data_file == out / "data" / "chunk-000" / "file-000.parquet"
    data = pq.read_table(data_file)
    assert set(info["features"]) == set(data.column_names)
    n = info["total_frames"]
    assert data.num_rows == n == _frames_rows(demo)
    assert data.column("index").to_pylist() == list(range(n)) and set(data.column("task_index").to_pylist()) == {0}

    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    (decode,) = [e for e in _current(demo) if e["stage"] == "decode"]
    frames = pq.read_table(decode["data"], columns=["recording", "trajectory"])
    n_episodes = len(set(zip(frames.column("recording").to_pylist(), frames.column("trajectory").to_pylist())))  # one per (recording, trajectory)
    assert len(episodes) == info["total_episodes"] == n_episodes > 1 and info["splits"] == {"train": f"0:{n_episodes}"}
    ep_col = np.asarray(data.column("episode_index").to_numpy())
    fi = np.asarray(data.column("frame_index").to_numpy())
    ts = np.asarray(data.column("timestamp").to_numpy())
    state = np.stack(data.column("observation.state").to_numpy(zero_copy_only=False))
    action = np.stack(data.column("action").to_numpy(zero_copy_only=False))
    for ep in episodes:
        a, b = ep["dataset_from_index"], ep["dataset_to_index"]
        assert ep["length"] == b - a and (ep_col[a:b] == ep["episode_index"]).all() and ep["tasks"] == ["navigate scene B"]
        assert (fi[a:b] == np.arange(b - a)).all() and ts[a] == 0
        assert np.allclose(ts[a:b], fi[a:b] / info["fps"], atol=0.5 / info["fps"])  # resampled at rate_hz
        # action = the next two poses in the robot's frame: rotate back and add, and the pose follows
        x, y, yaw = state[a:b].T
        dx, dy = action[a:b - 1, 0], action[a:b - 1, 1]
        assert np.allclose(x[:-1] + np.cos(yaw[:-1]) * dx - np.sin(yaw[:-1]) * dy, x[1:], atol=1e-3)
        assert np.allclose(y[:-1] + np.sin(yaw[:-1]) * dx + np.cos(yaw[:-1]) * dy, y[1:], atol=1e-3)
        assert np.allclose(action[b - 1], 0)  # the last frame has nowhere to go
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    assert tasks.index.name == "task" and tasks.loc["navigate scene B", "task_index"] == 0

    # the camera frames are the decode entry's JPEG bytes, as an HF Image feature
    (decode,) = [e for e in _current(demo) if e["stage"] == "decode"]
    jpeg = pq.read_table(decode["data"]).column("image").to_pylist()
    assert [img["bytes"] for img in data.column("observation.images.front").to_pylist()] == jpeg
    ds = datasets.load_dataset("parquet", data_files=str(data_file), split="train")
    assert isinstance(ds.features["observation.images.front"], datasets.Image)
    assert list(ds[0]["observation.images.front"].size) == cam["shape"][1::-1]


def _readme_examples() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text.split("\n## Reading artifacts\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def test_readme_reading_examples_run(demo: Path, tmp_path: Path) -> None:
    examples = _readme_examples()
    assert len(examples) == 5
    (project,) = [e for e in _current(demo) if e["stage"] == "project"]
    out = tmp_path / "hf"
    run_cli(["export", "--scene", "B", "--format", "hf", "--out", str(out)], demo, check=True)
    rows = int(project["rows"])
    reference = pq.read_table(project["data"])
    first_trajectory = int(np.count_nonzero(np.asarray(reference.column("trajectory").to_numpy()) == 0))
    scopes = []
    for code in examples:
        scope: dict = {"data": project["data"], "out": str(out)}  # type: ignore[type-arg]
        exec(compile(code, "README.md", "exec"), scope)
        scopes.append(scope)
    pandas_df, polars_df, arrow, duck, hf = scopes
    # what each example's comment promises
    assert len(pandas_df["df"]) == rows and pandas_df["df"]["ball"].iloc[0].shape == (128,) and pandas_df["df"]["ball"].iloc[0].dtype == np.float32
    assert polars_df["df"].columns == ["scene", "frame", "ball"] and polars_df["df"].height == first_trajectory > 0
    assert arrow["table"].num_rows == rows and arrow["unit"] == b"1 (curvature units)"
    assert len(duck["df"]) == rows and len(duck["df"]["ball"].iloc[0]) == 128
    assert hf["ds"].num_rows == rows
    assert hf["frames"].num_rows == project["rows"]


def test_a_lerobot_export_decodes_back_into_the_same_frames(demo: Path, tmp_path: Path) -> None:
    """export --format lerobot, then the folder as a recording of the LeRobot source: the frames come back."""
    from tests.fixtures.decode_run import decode

    out = tmp_path / "lr"
    run_cli(["export", "--scene", "B", "--format", "lerobot", "--out", str(out)], demo, check=True)
    (entry,) = [e for e in _current(demo) if e["stage"] == "decode"]
    frames = pq.read_table(entry["data"]).sort_by([("recording", "ascending"), ("trajectory", "ascending"), ("frame", "ascending")])
    back = decode(out)
    assert back.report.info["format"] == "lerobot" and back.report.info["lerobot_episodes"] == json.loads((out / "meta" / "info.json").read_text())["total_episodes"]
    assert back.table.num_rows == frames.num_rows and back.warnings == []
    assert back.col("image") == frames.column("image").to_pylist()  # the JPEG bytes, unchanged
    for c in ("x", "y", "yaw"):  # observation.state is float32 in the dataset
        assert np.allclose(back.col(c), frames.column(c).to_pylist(), atol=1e-4, rtol=0), c
    assert back.col("frame") == frames.column("frame").to_pylist()
    # every exported episode is one trajectory again, in the same order
    lengths = [len(list(g)) for _, g in itertools.groupby(back.col("trajectory"))]
    assert lengths == [ep["length"] for ep in pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()]


def test_a_killed_export_never_leaves_out_looking_complete_and_a_rerun_finishes_it(demo: Path, tmp_path: Path) -> None:
    """SIGKILL while the dataset is written: --out is absent (never a folder with some of the parts); the rerun cleans up."""
    import os
    import signal
    import subprocess
    import time

    from tests.conftest import CLI, cli_env

    out = tmp_path / "pq"
    proc = subprocess.Popen([*CLI, "export", "--scene", "B", "--format", "parquet", "--out", str(out)], cwd=demo,
                            env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while proc.poll() is None and not any(tmp_path.glob("*pq*/data")):  # killed once it writes, wherever it writes
        assert time.monotonic() < deadline
        time.sleep(0.002)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # killed before the end: nothing at --out; finished first (a fast machine): the whole export
    assert not out.exists() or (out / "export.json").is_file(), sorted(p.name for p in out.iterdir())
    run_cli(["export", "--scene", "B", "--format", "parquet", "--out", str(out), "--force"], demo, check=True)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".pq.")] == [], "the killed export's folder is left"
    assert pq.read_table(out / "data").num_rows == _frames_rows(demo)


def test_export_refuses_targets_it_must_not_write_in_one_line(demo: Path, tmp_path: Path) -> None:
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    forced = run_cli(["export", "--scene", "B", "--out", str(mine), "--force"], demo, HYPERDCM_DEBUG="0")
    assert forced.returncode == 2 and "holds no export.json" in forced.stderr, forced.stderr
    assert (mine / "notes.txt").read_text() == "keep me", "--force deleted a folder that was not an export"
    (tmp_path / "afile").write_text("x")
    for out, says in ((tmp_path / "afile", "is a file"), (tmp_path / "afile" / "x", "a folder above it is a file")):
        proc = run_cli(["export", "--scene", "B", "--out", str(out)], demo, HYPERDCM_DEBUG="0")
        assert proc.returncode == 2 and says in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    # --force over an earlier export replaces it whole
    out = tmp_path / "lr"
    run_cli(["export", "--scene", "B", "--format", "lerobot", "--out", str(out)], demo, check=True)
    run_cli(["export", "--scene", "B", "--format", "hf", "--out", str(out), "--force"], demo, check=True)
    assert json.loads((out / "export.json").read_text())["format"] == "hf" and not (out / "meta").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".lr.")] == []


def test_export_of_a_config_whose_frames_are_not_built_is_exit_6_with_the_command(demo: Path, tmp_path: Path) -> None:
    # a decode setting never built: the same "not built" failure as train's, with the command that builds it
    proc = run_cli(["export", "--scene", "B", "--out", str(tmp_path / "out"), "--set", "decode.rate_hz=3.0"], demo)
    assert proc.returncode == 6 and proc.stdout == "", proc
    assert "scene B: decode is not built for the current config" in proc.stderr
    assert "hyperdcm-pipe run decode --scene B" in proc.stderr and not (tmp_path / "out").exists()


def test_a_full_folder_is_offered_force_only_when_it_holds_an_earlier_export(tmp_path: Path) -> None:
    # --force replaces an earlier export and refuses any other folder, so the refusal of a folder that is
    # no export must not tell the user to pass --force (which is then refused in turn)
    from exporting.output import RECEIPT, prepare
    from pipeline.errors import ConfigError

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(ConfigError) as refused:
        prepare(mine, force=False)
    assert "--force" not in str(refused.value) and "is not empty" in str(refused.value), refused.value
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / RECEIPT).write_text("{}")
    with pytest.raises(ConfigError) as offered:
        prepare(earlier, force=False)
    assert "an earlier export" in str(offered.value) and "--force" in str(offered.value), offered.value
    assert (mine / "notes.txt").read_text() == "keep me"
