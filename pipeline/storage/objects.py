"""The few object-store operations the object backend needs, and a client over any pyarrow filesystem.

Keys are relative to the store's root (``numbers/ab/<key>/manifest.json``).
The one operation that carries the store's safety is the **create-only put**
(``put(..., if_none_match=True)``): it must fail with
:class:`PreconditionFailed` when the object exists, atomically, so two writers
of one entry never both publish a manifest. S3 does this server-side
(``If-None-Match: *``, :mod:`pipeline.storage.s3`). For other filesystems,
:class:`FsObjectClient` uses a hard link on the local filesystem (atomic) and
otherwise a check-then-write, which leaves a window of one round trip in
which two writers can both "win" (the later manifest stands whole, the
earlier writer's read-back notices it lost).
"""

from __future__ import annotations

import hashlib
import os
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import pyarrow.fs as pafs


class PreconditionFailed(Exception):
    """A conditional put found the object (if_none_match) or another version (if_match)."""


@dataclass(frozen=True)
class ObjInfo:
    key: str  # relative to the store root
    size: int
    mtime: float  # epoch seconds
    etag: str | None = None


@dataclass(frozen=True)
class UploadInfo:
    """A multipart upload begun and neither completed nor aborted: its parts are stored and billed, but no object shows them."""

    key: str  # relative to the store root
    upload_id: str
    initiated: float  # epoch seconds


class ObjectClient(Protocol):
    #: the pyarrow filesystem entries' parts are read through, and how the root is spelled on it
    fs: pafs.FileSystem
    atomic_create: bool

    def fs_path(self, key: str) -> str: ...

    def uri(self, key: str = "") -> str: ...

    def get(self, key: str) -> tuple[bytes, str] | None:
        """(content, etag), None when absent."""
        ...

    def put(self, key: str, data: bytes, if_none_match: bool = False, if_match: str | None = None) -> str:
        """Write ``data``; return the new etag. Raise PreconditionFailed when a condition does not hold."""
        ...

    def upload(self, key: str, path: Path) -> None: ...

    def list(self, prefix: str) -> Iterator[ObjInfo]:
        """Every object under ``prefix`` (a "directory" ending in /, or "" for all), any depth."""
        ...

    def list_dirs(self, prefix: str) -> list[str]:
        """The immediate sub-"directories" of ``prefix`` (names only)."""
        ...

    def delete(self, keys: list[str]) -> None: ...

    def list_uploads(self, prefix: str) -> Iterator[UploadInfo]:
        """Unfinished multipart uploads under ``prefix`` (none where the filesystem has no multipart uploads)."""
        ...

    def abort_upload(self, key: str, upload_id: str) -> None: ...

    def read_chunks(self, key: str) -> Iterator[bytes]: ...

    def copy(self, src: str, dst: str) -> None: ...


def _etag(data: bytes) -> str:
    return hashlib.md5(data, usedforsecurity=False).hexdigest()


class FsObjectClient:
    """Object operations over any ``pyarrow.fs.FileSystem`` (local, GCS, HDFS, fsspec via PyFileSystem)."""

    def __init__(self, fs: pafs.FileSystem, base: str, uri_prefix: str | None = None) -> None:
        self.fs = fs
        self.base = base.rstrip("/")
        self._uri_prefix = uri_prefix if uri_prefix is not None else f"{fs.type_name}://{self.base}"
        self.atomic_create = isinstance(fs, pafs.LocalFileSystem)

    def fs_path(self, key: str) -> str:
        return f"{self.base}/{key}" if key else self.base

    def uri(self, key: str = "") -> str:
        return f"{self._uri_prefix}/{key}" if key else self._uri_prefix

    def get(self, key: str) -> tuple[bytes, str] | None:
        try:
            with self.fs.open_input_stream(self.fs_path(key)) as f:
                data = f.read()
        except (FileNotFoundError, OSError) as exc:
            if isinstance(exc, FileNotFoundError) or self.fs.get_file_info(self.fs_path(key)).type == pafs.FileType.NotFound:
                return None
            raise
        return data, _etag(data)

    def _write(self, path: str, data: bytes) -> None:
        parent = path.rsplit("/", 1)[0]
        self.fs.create_dir(parent, recursive=True)
        with self.fs.open_output_stream(path) as f:
            f.write(data)

    def put(self, key: str, data: bytes, if_none_match: bool = False, if_match: str | None = None) -> str:
        path = self.fs_path(key)
        if if_none_match and self.atomic_create:
            tmp = f"{path}.{uuid.uuid4().hex}.tmp"
            self._write(tmp, data)
            try:
                os.link(tmp, path)  # fails if the name exists, atomically
            except FileExistsError:
                raise PreconditionFailed(key) from None
            finally:
                os.unlink(tmp)
            return _etag(data)
        if if_none_match or if_match is not None:
            current = self.get(key)
            if if_none_match and current is not None:
                raise PreconditionFailed(key)
            if if_match is not None and (current is None or current[1] != if_match):
                raise PreconditionFailed(key)
        if isinstance(self.fs, pafs.LocalFileSystem):  # whole or nothing, as an object store's put
            tmp = f"{path}.{uuid.uuid4().hex}.tmp"
            self._write(tmp, data)
            os.replace(tmp, path)
        else:
            self._write(path, data)
        return _etag(data)

    def upload(self, key: str, path: Path) -> None:
        dest = self.fs_path(key)
        self.fs.create_dir(dest.rsplit("/", 1)[0], recursive=True)
        pafs.copy_files(str(path), dest, destination_filesystem=self.fs)

    def list(self, prefix: str) -> Iterator[ObjInfo]:
        root = self.fs_path(prefix.rstrip("/"))
        try:
            infos = self.fs.get_file_info(pafs.FileSelector(root, recursive=True, allow_not_found=True))
        except NotADirectoryError:
            return
        cut = len(self.base) + 1
        for info in sorted(infos, key=lambda i: i.path):
            if info.type != pafs.FileType.File or info.path.endswith(".tmp"):
                continue
            mtime = info.mtime.timestamp() if info.mtime is not None else 0.0
            yield ObjInfo(info.path[cut:], int(info.size or 0), mtime)

    def list_dirs(self, prefix: str) -> list[str]:
        root = self.fs_path(prefix.rstrip("/"))
        infos = self.fs.get_file_info(pafs.FileSelector(root, recursive=False, allow_not_found=True))
        return sorted(i.base_name for i in infos if i.type == pafs.FileType.Directory)

    def delete(self, keys: list[str]) -> None:
        for k in keys:
            try:
                self.fs.delete_file(self.fs_path(k))
            except FileNotFoundError:
                pass

    def list_uploads(self, prefix: str) -> Iterator[UploadInfo]:
        return iter(())  # a pyarrow filesystem writes a file whole or not at all, as far as listing shows

    def abort_upload(self, key: str, upload_id: str) -> None:
        pass

    def read_chunks(self, key: str) -> Iterator[bytes]:
        with self.fs.open_input_stream(self.fs_path(key)) as f:
            while chunk := f.read(8 << 20):
                yield chunk

    def copy(self, src: str, dst: str) -> None:
        d = self.fs_path(dst)
        self.fs.create_dir(d.rsplit("/", 1)[0], recursive=True)
        self.fs.copy_file(self.fs_path(src), d)

