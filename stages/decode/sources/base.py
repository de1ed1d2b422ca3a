"""The reader interface every recording format implements.

A reader is read twice, which is what keeps decode's memory flat:

1. :meth:`RecordingReader.scan` streams *timestamps*: one :class:`ImageStamp`
   per image message (no pixels) and one :class:`PoseStamp` per pose message
   (decoded, they are tiny). Already-sampled formats (processed folders,
   RECON HDF5) carry the pose on the image stamp instead.
2. The stage samples, pairs and plans from those timestamps, then asks
   :meth:`RecordingReader.read_images` for exactly the images it keeps. Only
   those are deserialised and decoded.

Image keys are opaque integers a reader hands out in ``scan`` and recognises
in ``read_images`` (message ordinals per topic, frame indices, ...).

Readers record lost or damaged data in the :class:`~pipeline.stage.StageReport`
they are given (counters plus a warning saying where), and raise
:class:`~pipeline.errors.SourceError` / :class:`~pipeline.errors.ConfigError`
with a message naming the file for anything they cannot work around.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple, Union

from pipeline.stage import StageReport

if TYPE_CHECKING:
    import numpy as np

    from stages.decode.config import DecodeConfig

# Message types decode understands, by the names readers report (ROS 2 style;
# rosbags reports ROS 1 types under the same names).
IMAGE_TYPES = (
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "foxglove.CompressedImage",
    "foxglove.RawImage",
)
POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "foxglove.PoseInFrame",
)


def normalise_type(name: str) -> str:
    """``sensor_msgs/Image`` (ROS 1) -> ``sensor_msgs/msg/Image``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


class ImageStamp(NamedTuple):
    topic: str
    key: int
    t_ns: int | None  # None: the message had no usable timestamp
    segment: int = 0  # readers of pre-cut data (one folder per trajectory) never join segments
    pose: tuple[float, float, float] | None = None  # (x, y, yaw) for already-sampled formats


class PoseStamp(NamedTuple):
    """A pose as recorded; the stage turns it into the base frame (:mod:`stages.decode.pose_frames`)."""

    topic: str
    t_ns: int | None
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float


ScanEvent = Union[ImageStamp, PoseStamp]


@dataclass(frozen=True)
class EncodedImage:
    """A compressed image as stored (JPEG, PNG, ...)."""

    data: bytes | memoryview
    format: str  # the message's format string, lower-cased ("jpeg", "png", "rgb8; jpeg compressed bgr8", ...)


@dataclass(frozen=True)
class RawImage:
    """An uncompressed ``sensor_msgs/Image`` (or ``foxglove.RawImage``)."""

    width: int
    height: int
    encoding: str
    step: int
    is_bigendian: bool
    data: bytes | memoryview


@dataclass(frozen=True)
class CorruptImage:
    """An image message that could not even be deserialised."""

    reason: str


ImagePayload = Union[EncodedImage, RawImage, CorruptImage]


@dataclass
class TopicInfo:
    topic: str
    msgtype: str
    count: int | None = None  # messages, when the container says so


@dataclass
class TopicTable:
    """Topics of a recording, for detection and for error messages."""

    topics: dict[str, TopicInfo] = field(default_factory=dict)

    def add(self, topic: str, msgtype: str, count: int | None = None) -> None:
        info = self.topics.get(topic)
        if info is None:
            self.topics[topic] = TopicInfo(topic, msgtype, count)
        elif count is not None:
            info.count = (info.count or 0) + count

    def of_types(self, types: Collection[str]) -> list[TopicInfo]:
        return [t for t in self.topics.values() if t.msgtype in types]

    def describe(self) -> str:
        if not self.topics:
            return "(none)"
        parts = []
        for t in sorted(self.topics.values(), key=lambda t: t.topic):
            n = f", {t.count} messages" if t.count is not None else ""
            parts.append(f"{t.topic} ({t.msgtype}{n})")
        return ", ".join(parts)


class RecordingReader(ABC):
    """One recording, read as two streams (see the module docstring)."""

    #: format name as in DecodeConfig.format
    format: str = ""
    #: True for formats whose frames are already sampled and carry their pose
    presampled: bool = False

    def __init__(self, path: Path, report: StageReport) -> None:
        self.path = path
        self.report = report

    def known_topics(self) -> TopicTable | None:
        """Topics, if the container lists them up front (None: only a scan finds them)."""
        return None

    @abstractmethod
    def scan(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        """Stream image and pose stamps of the given topics (None: every topic of a known type).

        Yields in read order (which need not be time order: the stage sorts).
        After it finishes, :meth:`topics` describes every topic seen.
        """

    @abstractmethod
    def topics(self) -> TopicTable:
        """Every topic seen (all of them after a full scan)."""

    @abstractmethod
    def read_images(self, topic: str, keys: Collection[int]) -> Iterator[tuple[int, ImagePayload]]:
        """Yield ``(key, payload)`` for the wanted keys, in read order; missing keys are simply absent."""

    def recorded_order(self, topic: str) -> np.ndarray | None:
        """For a reader whose :meth:`scan` does not yield ``topic`` in the order it was recorded: one sort key
        (int64) per stamp the scan yielded on the topic, in the scan's order, that sorts them into the
        recorded order; None: the scan's order is the recorded order.

        The stage looks for a clock reset in the recorded order: a library that hands messages over sorted by
        log time (rosbags) hides one, and sorting interleaves the two stretches that share the same times.
        """
        return None

    def platform(self) -> dict[str, str] | None:
        """The recording platform's own description, when the file carries one (the built-in simulator's
        metadata record); None for recordings from elsewhere."""
        return None

    def close(self) -> None:  # noqa: B027 - optional hook
        pass

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class RecordingFormat:
    """A recording format: declared in its reader's module as ``FORMAT``, listed under its
    ``decode.format`` name in :data:`stages.decode.sources.FORMATS`."""

    #: how "decode reads ..." lists it in error messages, e.g. "RECON HDF5"
    reads: str
    #: the reader of one recording with a decode config
    open: Callable[[Path, DecodeConfig, StageReport], RecordingReader]
    #: whether ``path`` is one (cheap: magic bytes or folder layout); ``head`` is the file's first
    #: 16 bytes, None for a folder
    detect: Callable[[Path, bytes | None], bool]
    #: file name endings that promise this format (a file that has one but fails ``detect`` is damaged)
    suffixes: tuple[str, ...] = ()
    #: how the error for an unrecognised folder names it ("a ROS 2 bag (metadata.yaml)"); None: files only
    folder: str | None = None
