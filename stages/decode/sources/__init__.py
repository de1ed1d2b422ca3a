"""Recording readers, one module per format, behind :class:`base.RecordingReader`; the table of formats.

:data:`FORMATS` is the one table of formats: ``decode.format`` name -> the
reader module that declares it (its ``FORMAT``, a
:class:`base.RecordingFormat`: detection, opener, how messages name it).
``decode.format``, detection and the error messages read it, so a new format
is its module plus one line here. Modules are named, not imported, so that
validating a config imports no reader (and no numpy, mcap, rosbags or h5py).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.errors import SourceError
from pipeline.stage import StageReport
from stages.decode.sources.base import RecordingFormat, RecordingReader

if TYPE_CHECKING:
    from stages.decode.config import DecodeConfig

#: in detection order: the first format whose test passes reads the recording
FORMATS: dict[str, str] = {
    "mcap": "stages.decode.sources.mcap_ros2",
    "rosbag": "stages.decode.sources.rosbag",
    "lerobot": "stages.decode.sources.lerobot",
    "processed": "stages.decode.sources.processed",
    "recon": "stages.decode.sources.recon",
}


def recording_format(name: str) -> RecordingFormat:
    fmt: RecordingFormat = importlib.import_module(FORMATS[name]).FORMAT
    return fmt


def detect_format(path: Path) -> str:
    """The name of the first format in :data:`FORMATS` that recognises the file's magic bytes or the folder's layout."""
    if not path.exists():
        raise SourceError(f"{path}: recording not found; fix its path in the project config")
    formats = {name: recording_format(name) for name in FORMATS}
    if path.is_dir():
        for name, fmt in formats.items():
            if fmt.folder is not None and fmt.detect(path, None):
                return name
        folders = [f.folder for f in formats.values() if f.folder is not None]
        raise SourceError(
            f"{path}: a folder that is neither {' nor '.join(folders)}; point the project config at a recording"
            + _files_inside_hint(path, formats)
        )
    size = path.stat().st_size
    if size == 0:
        raise SourceError(f"{path}: the recording is empty (0 bytes)")
    with open(path, "rb") as f:
        head = f.read(16)
    for name, fmt in formats.items():
        if fmt.detect(path, head):
            return name
    suffix = path.suffix.lower()
    if any(suffix in f.suffixes for f in formats.values()):
        raise SourceError(
            f"{path}: the name says {suffix} but the content is not a valid {suffix} file "
            f"(first bytes {head[:8]!r}); the file is damaged or mislabelled"
        )
    *others, last = [f.reads for f in formats.values()]
    raise SourceError(
        f"{path}: unknown recording type (first bytes {head[:8]!r}); decode reads {', '.join(others)} and {last}; "
        f"set decode.format if it is one of them"
    )


def _files_inside_hint(folder: Path, formats: dict[str, RecordingFormat]) -> str:
    """Where a folder holds recording files (a bag split into ``run_0.bag, run_1.bag``), the glob that lists them:
    a folder is read as one recording only in the layouts above, never as the files in it."""
    suffixes = {s for f in formats.values() for s in f.suffixes}
    try:
        found = sorted({p.suffix.lower() for p in folder.iterdir() if p.suffix.lower() in suffixes and p.is_file()})
    except OSError:
        return ""
    if not found:
        return ""
    return f" (it holds {', '.join(found)} files: list them, e.g. \"{folder}/*{found[0]}\", each file is a recording)"


def open_reader(path: Path, config: DecodeConfig, report: StageReport) -> RecordingReader:
    fmt = config.format if config.format != "auto" else detect_format(path)
    if not path.exists():
        raise SourceError(f"{path}: recording not found; fix its path in the project config")
    if fmt not in FORMATS:  # pragma: no cover - the config validates it
        raise SourceError(f"{path}: unknown format {fmt!r}")
    return recording_format(fmt).open(path, config, report)
