"""Recordings from the internet are untrusted: hostile metadata and bytes are refused, never obeyed."""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.errors import SourceError
from tests.fixtures.decode_run import Decoded, decode
from tests.fixtures.lerobot_dataset import CAMERA, write_lerobot, write_lerobot_v2
from tests.fixtures.recordings import make_scene, mcap_to_ros1, write_mcap, write_processed


@pytest.fixture(scope="module")
def ref(tmp_path_factory: pytest.TempPathFactory) -> Decoded:
    return decode(write_mcap(tmp_path_factory.mktemp("ref") / "scene.mcap", make_scene()), pose_pairing="nearest")


def _set_info(root: Path, **fields: Any) -> None:
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info.update(fields)
    info_path.write_text(json.dumps(info))


def test_a_lerobot_video_path_outside_the_dataset_is_refused_not_read(ref: Decoded, tmp_path: Path) -> None:
    root = write_lerobot(tmp_path / "ds", ref.table.slice(0, 40), video=True)
    video = root / "videos" / CAMERA / "chunk-000" / "file-000.mp4"
    outside = tmp_path / "elsewhere.mp4"
    outside.write_bytes(video.read_bytes())  # a real video, so only the path check can stop decode reading it
    for template in ("../elsewhere.mp4", str(outside), "videos/../../elsewhere.mp4"):
        _set_info(root, video_path=template)
        with pytest.raises(SourceError, match=r"info\.json: field 'video_path' .* outside the dataset folder"):
            decode(root)


def test_a_lerobot_v2_video_path_outside_the_dataset_is_refused(ref: Decoded, tmp_path: Path) -> None:
    root = write_lerobot_v2(tmp_path / "ds", ref.table.slice(0, 40), video=True)
    _set_info(root, video_path="/etc/{video_key}/episode_{episode_index:06d}.mp4")
    with pytest.raises(SourceError, match=r"info\.json: field 'video_path' .* outside the dataset folder"):
        decode(root)


@pytest.mark.parametrize(
    "template",
    [
        "videos/{chunk_index:>999999999}.mp4",  # pads to a gigabyte before any file is looked at
        "videos/{video_key.__class__.__mro__}/{file_index}.mp4",  # reaches into Python objects
        "videos/{chunk_index!r}.mp4",
        "videos/{0}.mp4",
    ],
)
def test_a_lerobot_template_with_other_fields_or_specs_is_refused(ref: Decoded, tmp_path: Path, template: str) -> None:
    root = write_lerobot(tmp_path / "ds", ref.table.slice(0, 40), video=True)
    _set_info(root, video_path=template)
    with pytest.raises(SourceError, match=r"info\.json: field 'video_path' .* cannot be filled: field .*zero-padded"):
        decode(root)


def test_a_lerobot_template_that_is_not_a_string_is_an_error_not_a_crash(ref: Decoded, tmp_path: Path) -> None:
    root = write_lerobot(tmp_path / "ds", ref.table.slice(0, 40), video=True)
    _set_info(root, video_path=["videos"])
    with pytest.raises(SourceError, match=r"info\.json: field 'video_path' \['videos'\] is not a string"):
        decode(root)


class _Reduce:
    """Pickles as ``func(*args)``: what a hostile traj_data.pkl can ask the unpickler to call."""

    def __init__(self, func: Any, *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return self.func, self.args


def _reconstruct() -> Any:
    try:
        from numpy._core.multiarray import _reconstruct as fn
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct as fn
    return fn


def _decode_with_traj_pickle(ref: Decoded, tmp_path: Path, raw: bytes) -> Decoded:
    """Decode the reference frames as a processed folder whose scene_1 has ``raw`` as its traj_data.pkl;
    that trajectory must be the one counted unreadable."""
    root = write_processed(tmp_path / "proc", ref.table)
    (root / "scene_1" / "traj_data.pkl").write_bytes(raw)
    out = decode(root)
    assert out.counters["trajectories_unreadable"] == 1
    return out


@pytest.mark.parametrize(
    "position",
    [
        # 20 million references to None (160 MB here; a few more digits and the machine's memory)
        _Reduce(np.ndarray, (20_000_000,), np.dtype("O")),
        _Reduce(_reconstruct(), np.ndarray, (20_000_000,), b"O"),
    ],
    ids=["ndarray", "_reconstruct"],
)
def test_a_traj_data_pickle_asking_for_a_huge_array_is_refused(
    ref: Decoded, tmp_path: Path, position: Any
) -> None:
    raw = pickle.dumps({"position": position, "yaw": [0.0]})
    assert len(raw) < 300
    out = _decode_with_traj_pickle(ref, tmp_path, raw)
    assert any("scene_1/traj_data.pkl" in w and "larger than" in w for w in out.warnings), out.warnings


def test_a_traj_data_pickle_repeating_one_list_is_refused_before_it_expands(ref: Decoded, tmp_path: Path) -> None:
    row = [0.0] * 1000
    rows = [row] * 20_000  # the memo stores `row` once: 20 million numbers in ~50 kB of pickle
    raw = pickle.dumps({"position": rows, "yaw": rows})
    assert len(raw) < 100_000
    out = _decode_with_traj_pickle(ref, tmp_path, raw)
    assert any("scene_1/traj_data.pkl" in w and "over and over" in w for w in out.warnings), out.warnings


def _decode_traced(path: Path) -> tuple[Decoded, int]:
    """Decode ``path``; the result and the peak of Python's allocations while it ran (bytes)."""
    import tracemalloc

    tracemalloc.start()
    try:
        out = decode(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return out, peak


def _zstd_bomb(expands_to: int, fill: int) -> bytes:
    """A zstd frame stating its content size that expands to ``expands_to`` zero bytes, then a skippable
    frame padding it to ``fill`` bytes (so it can replace a chunk's records without moving any offset)."""
    import struct

    import zstandard

    comp = zstandard.ZstdCompressor().compressobj(size=expands_to)
    block = bytes(1 << 20)
    frame = b"".join(comp.compress(block) for _ in range(expands_to >> 20)) + comp.flush()
    pad = fill - len(frame) - 8
    assert pad >= 0, (len(frame), fill)
    return frame + struct.pack("<II", 0x184D2A50, pad) + bytes(pad)


@pytest.mark.parametrize("summary", [True, False], ids=["indexed", "cut_before_its_summary"])
def test_a_zstd_chunk_that_expands_past_its_declared_size_is_lost_without_the_memory(
    tmp_path: Path, summary: bool
) -> None:
    import struct

    from mcap.reader import make_reader

    path = write_mcap(tmp_path / "z.mcap", make_scene(), compression="zstd", chunk_size=50_000)
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    chunk = chunks[len(chunks) // 2]
    at = chunk.chunk_start_offset + 9 + 8 + 8 + 8 + 4
    (clen,) = struct.unpack_from("<I", data, at)
    at += 4 + clen
    (rlen,) = struct.unpack_from("<Q", data, at)
    data[at + 8 : at + 8 + rlen] = _zstd_bomb(256 << 20, rlen)  # ~8 kB of frame stating 256 MB
    if not summary:  # a recording cut short (the robot lost power): no index, every chunk is read in order
        del data[chunks[-1].chunk_start_offset + chunks[-1].chunk_length :]
    bomb = tmp_path / "bomb.mcap"
    bomb.write_bytes(bytes(data))
    del data
    out, peak = _decode_traced(bomb)
    assert out.counters["messages_lost"] > 0
    assert any(f"the chunk at byte {chunk.chunk_start_offset}" in w and "does not decompress" in w for w in out.warnings)
    assert peak < 64 << 20, f"decoding the bomb took {peak >> 20} MB"


def _ros1_chunks(data: bytes) -> list[tuple[int, int, int]]:
    """(record offset, data offset, data length) of each chunk record in a ROS 1 bag."""
    import struct

    out = []
    pos = data.index(b"\n") + 1
    while pos + 4 <= len(data):
        (hlen,) = struct.unpack_from("<I", data, pos)
        header, o = data[pos + 4 : pos + 4 + hlen], 0
        fields = {}
        while o < len(header):
            (flen,) = struct.unpack_from("<I", header, o)
            name, _, value = header[o + 4 : o + 4 + flen].partition(b"=")
            fields[name] = value
            o += 4 + flen
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        if fields.get(b"op") == b"\x05":
            out.append((pos, pos + 8 + hlen, dlen))
        pos += 8 + hlen + dlen
    return out


@pytest.mark.parametrize("name", ["bomb.bag", "bomb.bag.active"], ids=["rosbags", "record_by_record"])
def test_a_bz2_chunk_that_expands_past_its_declared_size_is_lost_without_the_memory(tmp_path: Path, name: str) -> None:
    import bz2

    mcap = write_mcap(tmp_path / "s.mcap", make_scene(), compression="none")
    bag = mcap_to_ros1(mcap, tmp_path / "s.bag", "bz2", chunk_threshold=50_000)
    data = bytearray(bag.read_bytes())
    chunks = _ros1_chunks(bytes(data))
    record, at, length = chunks[len(chunks) // 2]
    stream = bz2.compress(bytes(8 << 20))  # concatenated streams: bz2.decompress() expands them all
    bomb = stream * 32  # 256 MB in ~2 kB
    assert len(bomb) < length
    data[at : at + length] = bomb + bytes(length - len(bomb))
    bad = tmp_path / name  # ".bag" is read by rosbags, ".bag.active" record by record
    bad.write_bytes(bytes(data))
    del data
    out, peak = _decode_traced(bad)
    assert peak < 64 << 20, f"decoding the bomb took {peak >> 20} MB"
    assert any(f"the chunk at byte {record}" in w and "decompresses to more than" in w for w in out.warnings), out.warnings


def test_a_lerobot_info_json_nested_too_deep_is_an_error_not_a_traceback(ref: Decoded, tmp_path: Path) -> None:
    root = write_lerobot(tmp_path / "ds", ref.table.slice(0, 40))
    (root / "meta" / "info.json").write_text("[" * 100_000)
    with pytest.raises(SourceError, match=r"meta/info\.json: JSON nested too deep to read"):
        decode(root)
