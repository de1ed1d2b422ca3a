"""A recording format brought by one module (tests/test_extension_points.py registers it).

An "extrec" file is ``MAGIC`` and then, per frame, ``<x y yaw>`` as three
little-endian doubles, the JPEG's length as a uint32 and the JPEG: frames
already sampled at ``decode.processed_rate_hz``, each with its pose.
"""

from __future__ import annotations

import struct
from collections.abc import Collection, Iterator, Sequence
from pathlib import Path

from pipeline.stage import StageReport
from stages.decode.config import DecodeConfig
from stages.decode.sources.base import EncodedImage, ImagePayload, ImageStamp, RecordingFormat, RecordingReader, ScanEvent, TopicTable

MAGIC = b"EXTREC1\n"
TOPIC = "/extrec/image"
_FRAME = struct.Struct("<dddI")


def write(path: Path, frames: Sequence[tuple[float, float, float, bytes]]) -> Path:
    """An extrec file of ``(x, y, yaw, jpeg)`` frames."""
    with open(path, "wb") as f:
        f.write(MAGIC)
        for x, y, yaw, jpeg in frames:
            f.write(_FRAME.pack(x, y, yaw, len(jpeg)) + jpeg)
    return path


class ExtrecReader(RecordingReader):
    format = "extrec"
    presampled = True

    def __init__(self, path: Path, report: StageReport, rate_hz: float) -> None:
        super().__init__(path, report)
        data = path.read_bytes()[len(MAGIC) :]
        self.period_ns = int(round(1e9 / rate_hz))
        self.frames: list[tuple[tuple[float, float, float], bytes]] = []
        offset = 0
        while offset < len(data):
            x, y, yaw, n = _FRAME.unpack_from(data, offset)
            offset += _FRAME.size
            self.frames.append(((x, y, yaw), data[offset : offset + n]))
            offset += n

    def topics(self) -> TopicTable:
        table = TopicTable()
        table.add(TOPIC, "extrec frames", len(self.frames))
        return table

    def scan(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        for key, (pose, _) in enumerate(self.frames):
            yield ImageStamp(TOPIC, key, key * self.period_ns, 0, pose)

    def read_images(self, topic: str, keys: Collection[int]) -> Iterator[tuple[int, ImagePayload]]:
        for key in sorted(keys):
            yield key, EncodedImage(self.frames[key][1], "jpeg")


def _open(path: Path, config: DecodeConfig, report: StageReport) -> ExtrecReader:
    return ExtrecReader(path, report, config.processed_rate_hz)


FORMAT = RecordingFormat("extrec files", _open, lambda path, head: head is not None and head.startswith(MAGIC), suffixes=(".extrec",))
