"""The table of recording formats, and detecting and opening a recording with it.

:data:`FORMATS` is the one table of formats: each reader module declares its
:class:`base.RecordingFormat` (name, detection, opener), and ``decode.format``,
detection and the error messages read this table, so a new format is its
module plus one line here. Reader modules import their libraries (mcap,
rosbags, h5py) only when a recording is opened.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import SourceError
from pipeline.stage import StageReport
from stages.decode.config import DecodeConfig
from stages.decode.sources import lerobot, mcap_ros2, processed, recon, rosbag
from stages.decode.sources.base import RecordingFormat, RecordingReader

#: in detection order: the first format whose test passes reads the recording
FORMATS: dict[str, RecordingFormat] = {
    f.name: f for f in (mcap_ros2.FORMAT, rosbag.FORMAT, lerobot.FORMAT, processed.FORMAT, recon.FORMAT)
}


def detect_format(path: Path) -> str:
    """The name of the first format in :data:`FORMATS` that recognises the file's magic bytes or the folder's layout."""
    if not path.exists():
        raise SourceError(f"{path}: recording not found; fix its path in the project config")
    if path.is_dir():
        for fmt in FORMATS.values():
            if fmt.folder is not None and fmt.detect(path, None):
                return fmt.name
        folders = [f.folder for f in FORMATS.values() if f.folder is not None]
        raise SourceError(
            f"{path}: a folder that is neither {' nor '.join(folders)}; point the project config at a recording"
        )
    size = path.stat().st_size
    if size == 0:
        raise SourceError(f"{path}: the recording is empty (0 bytes)")
    with open(path, "rb") as f:
        head = f.read(16)
    for fmt in FORMATS.values():
        if fmt.detect(path, head):
            return fmt.name
    suffix = path.suffix.lower()
    if any(suffix in f.suffixes for f in FORMATS.values()):
        raise SourceError(
            f"{path}: the name says {suffix} but the content is not a valid {suffix} file "
            f"(first bytes {head[:8]!r}); the file is damaged or mislabelled"
        )
    *others, last = [f.reads for f in FORMATS.values()]
    reads = f"{', '.join(others)} and {last}"
    raise SourceError(
        f"{path}: unknown recording type (first bytes {head[:8]!r}); decode reads {reads}; set decode.format "
        f"if it is one of them"
    )


def open_reader(path: Path, config: DecodeConfig, report: StageReport) -> RecordingReader:
    fmt = config.format if config.format != "auto" else detect_format(path)
    if not path.exists():
        raise SourceError(f"{path}: recording not found; fix its path in the project config")
    if fmt not in FORMATS:  # pragma: no cover - the config validates it
        raise SourceError(f"{path}: unknown format {fmt!r}")
    return FORMATS[fmt].open(path, config, report)
