"""One seed gives one result whatever library releases are installed.

(a) The simulator's bytes for a seed hold no library version, and a generation
    under other version strings (opencv, numpy, mcap, mcap-ros2-support,
    monkeypatched where each is read) writes the identical file, which a
    rerun also takes as current.
(b) decode's train/test split follows what a recording holds: rewriting the
    same messages with another writer name in the header, another chunk
    compression and an extra metadata record (a new file digest) leaves the
    frames and the split alone; other trajectories move the split key.
"""

from __future__ import annotations

import json
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np
import pytest

from sim.config import SimConfig
from sim.generate import GENERATION_REPORT, generate_dataset
from stages.decode.split import assign_splits, frames_digest
from tests.fixtures.decode_run import decode

SMALL = SimConfig(image_width=64, image_height=48, recordings_per_scene=1, trajectories_per_scene=5, leg_min_s=3.0, leg_max_s=6.0, workers=1)


def _installed_versions() -> dict[str, str]:
    import mcap
    import numpy

    return {
        "opencv": cv2.__version__,
        "numpy": numpy.__version__,
        "mcap": version("mcap"),
        "mcap-ros2-support": version("mcap-ros2-support"),
        "mcap module": getattr(mcap, "__version__", version("mcap")),
    }


def _fake_versions(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every place a library version can be read from says something else."""
    import mcap.writer
    import mcap_ros2
    import mcap_ros2.writer
    import numpy

    import sim.generate

    monkeypatch.setattr(cv2, "__version__", "9.9.9-fake", raising=False)
    monkeypatch.setattr(numpy, "__version__", "8.8.8-fake")
    monkeypatch.setattr(mcap_ros2, "__version__", "7.7.7-fake")
    monkeypatch.setattr(mcap.writer, "LIBRARY_IDENTIFIER", "python mcap 6.6.6-fake")
    monkeypatch.setattr(mcap_ros2.writer, "_library_identifier", lambda: "python mcap 6.6.6-fake mcap-ros2-support/7.7.7-fake", raising=False)
    monkeypatch.setattr(sim.generate, "version", lambda name: f"{name}-5.5.5-fake")


def test_simulator_bytes_hold_no_library_version_and_do_not_move_with_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    first = generate_dataset(tmp_path / "first", "B", seed=2, config=SMALL)["B"][0]
    data = first.read_bytes()
    for name, v in _installed_versions().items():
        assert v.encode() not in data, f"the recording carries the {name} version {v}"
    assert b"python mcap" not in data and b"mcap-ros2-support" not in data
    assert b"hyperdcm-pipe sim" in data  # the header names the writer that decides the bytes
    # the versions are kept beside the files, for provenance
    report = json.loads((tmp_path / "first" / GENERATION_REPORT).read_text())
    assert report["recordings"]["B/rec_00.mcap"]["libraries"]["opencv"] == cv2.__version__

    _fake_versions(monkeypatch)
    second = generate_dataset(tmp_path / "second", "B", seed=2, config=SMALL)["B"][0]
    assert second.read_bytes() == data
    assert b"fake" not in second.read_bytes()
    assert json.loads((tmp_path / "second" / GENERATION_REPORT).read_text())["recordings"]["B/rec_00.mcap"]["libraries"]["opencv"] == "9.9.9-fake"

    # the file written under the real versions is current under the fake ones: nothing is rewritten
    events: list = []
    generate_dataset(tmp_path / "first", "B", seed=2, config=SMALL, progress=events.append)
    assert [e.status for e in events] == ["skipped"]
    assert first.read_bytes() == data


def _rewrite(src: Path, dst: Path, *, library: str, compression: str, extra_metadata: bool, drop_first_images: int = 0) -> Path:
    """The same schemas, channels and messages in a new file (optionally without the first images)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        messages = list(reader.iter_messages())
    with open(dst, "wb") as out:
        w = Writer(out, compression=CompressionType[compression])
        w.start(profile="ros2", library=library)
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {
            cid: w.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id], c.metadata) for cid, c in summary.channels.items()
        }
        skipped = 0
        for _schema, channel, message in messages:
            if channel.topic.endswith("compressed") and skipped < drop_first_images:
                skipped += 1
                continue
            w.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time, message.sequence)
        for name, md in metadata:
            w.add_metadata(name, md)
        if extra_metadata:
            w.add_metadata("converted_by", {"tool": "some-converter 1.2.3", "note": "no content here"})
        w.finish()
    return dst


def test_split_follows_content_not_incidental_bytes(tmp_path: Path) -> None:
    src = generate_dataset(tmp_path / "sim", "A", seed=5, config=SimConfig(**{**SMALL.__dict__, "trajectories_per_scene": 10}))["A"][0]
    ref = decode(src, digest="aa" * 32)
    assert ref.counters["trajectories"] >= 5  # enough for the split to have choices
    same = _rewrite(src, tmp_path / "converted.mcap", library="another-writer 4.2", compression="ZSTD", extra_metadata=True)
    assert same.read_bytes() != src.read_bytes()
    # the new bytes have a new digest (the artifact's name); the frames and their split stay
    other = decode(same, digest="bb" * 32)
    for column in ("timestamp_ns", "trajectory", "frame", "split", "x", "y", "image"):
        assert other.col(column) == ref.col(column), column
    assert other.report.info["split_key"] == ref.report.info["split_key"]
    assert set(other.col("recording")) != set(ref.col("recording"))

    # other trajectories are other content: another split key
    shorter = decode(_rewrite(src, tmp_path / "cut.mcap", library="x", compression="NONE", extra_metadata=False, drop_first_images=40), digest="aa" * 32)
    assert shorter.col("timestamp_ns") != ref.col("timestamp_ns")
    assert shorter.report.info["split_key"] != ref.report.info["split_key"]


def test_frames_digest_moves_with_every_content_column_and_draws_another_split() -> None:
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.integers(200_000_000, 300_000_000, size=400)).astype(np.int64)
    traj = np.repeat(np.arange(50), 8)
    x, y = rng.normal(size=400), rng.normal(size=400)
    key = frames_digest(t, traj, x, y)
    assert key == frames_digest(t.copy(), traj.copy(), x.copy(), y.copy())
    # a last-bit difference in a position (another libm) keeps the key
    assert key == frames_digest(t, traj, np.nextafter(x, np.inf), y)
    moved = [
        frames_digest(t + 1, traj, x, y),
        frames_digest(t, np.repeat(np.arange(40), 10), x, y),
        frames_digest(t, traj, x + 0.01, y),
        frames_digest(t, traj, x, y - 0.01),
    ]
    assert len({key, *moved}) == 1 + len(moved)
    base = assign_splits(50, 0.6, 0, key)
    for k in moved:
        other = assign_splits(50, 0.6, 0, k)
        assert other.sum() == base.sum() == 30  # exact 3 of 5 either way
        assert not np.array_equal(other, base)
