"""Storage backends under :class:`pipeline.store.ArtifactStore`.

* :class:`~pipeline.storage.local.LocalBackend`: a directory on a local disk
  or a shared filesystem (NFS, CephFS, Lustre); commits by ``rename``, per-key
  ``flock`` or soft (``mkdir`` + heartbeat) locks.
* :class:`~pipeline.storage.object_backend.ObjectBackend`: an object store
  (``s3://bucket/prefix``, or any ``pyarrow.fs`` URI); commits by a
  create-only manifest put, first manifest wins.

Only the store and these modules know where anything lies.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from pipeline.errors import StoreError
from pipeline.locks import LockMode

_URI = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.-]*)://")


def uri_scheme(root: str | Path) -> str | None:
    """``s3`` for ``s3://b/p``, ``file`` for ``file:///x``, None for a plain path."""
    m = _URI.match(str(root)) if isinstance(root, str) else None
    return m.group(1).lower() if m else None


def is_remote(root: str | Path) -> bool:
    return uri_scheme(root) not in (None, "file")


def local_path(root: str | Path) -> Path:
    if isinstance(root, str) and uri_scheme(root) == "file":
        from urllib.parse import unquote, urlparse

        return Path(unquote(urlparse(root).path))
    return Path(root)


#: how long pyarrow's GCS client retries a call that fails (its default, 15 minutes, looks like a hang: with no
#: network or credentials the first call of a command waited that long without a word)
GCS_RETRY_LIMIT_S = 30


def _bounded_retries(uri: str) -> str:
    """``uri`` with ``retry_limit_seconds`` for a GCS store that does not set it (a query option of its own wins)."""
    scheme = uri_scheme(uri)
    if scheme not in ("gs", "gcs") or "retry_limit_seconds=" in uri:
        return uri
    return f"{uri}{'&' if '?' in uri else '?'}retry_limit_seconds={GCS_RETRY_LIMIT_S}"


def open_backend(
    root: str | Path,
    lock_mode: LockMode = "flock",
    lock_timeout_s: float = 6 * 3600.0,
    stale_after_s: float = 60.0,
    s3_endpoint: str | None = None,
    s3_region: str | None = None,
) -> Any:
    scheme = uri_scheme(root)
    if scheme in (None, "file"):
        from pipeline.storage.local import LocalBackend

        return LocalBackend(local_path(root), lock_mode, lock_timeout_s, stale_after_s)
    from pipeline.storage.object_backend import ObjectBackend

    uri = str(root).rstrip("/")
    if scheme == "s3":
        from pipeline.storage.s3 import S3ObjectClient, S3Settings

        client: Any = S3ObjectClient(uri, S3Settings.resolve(s3_endpoint, s3_region))
    else:
        import pyarrow.fs as pafs

        from pipeline.storage.objects import FsObjectClient

        try:
            fs, base = pafs.FileSystem.from_uri(_bounded_retries(uri))
        except (ValueError, OSError) as exc:  # ArrowInvalid is a ValueError
            raise StoreError(f"{uri}: not a store location pyarrow can open ({exc})") from None
        client = FsObjectClient(fs, base, uri_prefix=uri)
    return ObjectBackend(client, lock_timeout_s=lock_timeout_s, stale_after_s=stale_after_s)
