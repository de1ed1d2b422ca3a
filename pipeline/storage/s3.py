"""S3 (and S3-compatible servers) for the object backend.

Control operations (manifests, locks, leases, pins, listing, deletes) go
through boto3, because only it can send the conditional headers that make a
commit create-only: ``put_object(IfNoneMatch="*")`` publishes a manifest only
if none exists, ``put_object(IfMatch=etag)`` renews or breaks a lock only if
nobody else touched it. Part files are uploaded with boto3 as well (multipart
above 8 MiB) and read through ``pyarrow.fs.S3FileSystem``, whose ranged reads
let Parquet fetch only the columns and row groups asked for.

Where the server is (in this order of precedence):

1. ``HYPERDCM_S3_ENDPOINT`` (e.g. ``http://127.0.0.1:9000``),
2. ``[store] s3_endpoint`` in hyperdcm.toml,
3. ``AWS_ENDPOINT_URL_S3``, then ``AWS_ENDPOINT_URL`` (the AWS SDKs' own variables),
4. otherwise AWS itself.

Region: ``HYPERDCM_S3_REGION``, ``[store] s3_region``, ``AWS_REGION``,
``AWS_DEFAULT_REGION``, else ``us-east-1``. Credentials come from the usual
AWS chain (environment, ``~/.aws``, instance role); nothing of them is stored.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from pipeline.errors import StoreError
from pipeline.storage.objects import ObjInfo, PreconditionFailed, UploadInfo


@dataclass(frozen=True)
class S3Settings:
    endpoint: str | None = None
    region: str | None = None

    @classmethod
    def resolve(cls, endpoint: str | None = None, region: str | None = None) -> S3Settings:
        env = os.environ
        ep = env.get("HYPERDCM_S3_ENDPOINT") or endpoint or env.get("AWS_ENDPOINT_URL_S3") or env.get("AWS_ENDPOINT_URL")
        rg = env.get("HYPERDCM_S3_REGION") or region or env.get("AWS_REGION") or env.get("AWS_DEFAULT_REGION") or "us-east-1"
        return cls(ep or None, rg)


def split_s3_uri(uri: str) -> tuple[str, str]:
    u = urlparse(uri)
    if u.scheme != "s3" or not u.netloc:
        raise StoreError(f"{uri}: expected s3://bucket/prefix")
    return u.netloc, u.path.strip("/")


def _missing_boto3() -> StoreError:
    return StoreError(
        "an s3:// store needs boto3 (conditional puts make its commits create-only); "
        'install it with `pip install "hyperdcm-pipe[s3]"`'
    )


class S3FsFactory:
    """Makes the ``pyarrow.fs.S3FileSystem`` on first use; pickles as its settings (for worker processes)."""

    def __init__(self, kwargs: dict[str, Any]) -> None:
        self.kwargs = dict(kwargs)
        self._fs: Any = None

    def __call__(self) -> Any:
        if self._fs is None:
            import pyarrow.fs as pafs

            self._fs = pafs.S3FileSystem(**self.kwargs)
        return self._fs

    def __reduce__(self) -> tuple[Any, ...]:
        return (S3FsFactory, (self.kwargs,))


class S3ObjectClient:
    atomic_create = True

    def __init__(self, uri: str, settings: S3Settings) -> None:
        try:
            import boto3
            from botocore.config import Config
        except ImportError:
            raise _missing_boto3() from None
        self.bucket, self.prefix = split_s3_uri(uri)
        self.settings = settings
        cfg: dict[str, Any] = {
            "retries": {"max_attempts": 5, "mode": "standard"},
            "max_pool_connections": 32,
            "connect_timeout": 10,
            "read_timeout": 120,
        }
        if settings.endpoint:
            cfg["s3"] = {"addressing_style": "path"}  # MinIO, moto, Ceph: no virtual-host DNS
        self.s3 = boto3.session.Session().client(
            "s3", endpoint_url=settings.endpoint, region_name=settings.region, config=Config(**cfg)
        )
        from botocore.exceptions import BotoCoreError, ClientError

        # ClientError: the server answered with an error; BotoCoreError: no answer (endpoint down,
        # no credentials). Both become one-line StoreErrors.
        self._ClientError = (ClientError, BotoCoreError)
        kw: dict[str, Any] = {"region": settings.region}
        if settings.endpoint:
            ep = urlparse(settings.endpoint)
            kw["endpoint_override"] = ep.netloc or ep.path
            kw["scheme"] = ep.scheme or "https"
        self.fs_factory = S3FsFactory(kw)

    @property
    def fs(self) -> Any:
        return self.fs_factory()

    # ---- naming -------------------------------------------------------
    def _k(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    def fs_path(self, key: str) -> str:
        return f"{self.bucket}/{self._k(key)}".rstrip("/")

    def uri(self, key: str = "") -> str:
        return f"s3://{self.fs_path(key)}"

    # ---- operations ---------------------------------------------------
    def _code(self, exc: Exception) -> str:
        return str(getattr(exc, "response", {}).get("Error", {}).get("Code", ""))

    def _wrap(self, exc: Exception, what: str) -> StoreError:
        return StoreError(f"{self.uri()}: {what} failed ({self._code(exc) or type(exc).__name__}: {exc})")

    def get(self, key: str) -> tuple[bytes, str] | None:
        try:
            r = self.s3.get_object(Bucket=self.bucket, Key=self._k(key))
        except self._ClientError as exc:
            if self._code(exc) in ("NoSuchKey", "404", "NotFound"):
                return None
            if self._code(exc) == "NoSuchBucket":
                raise StoreError(f"{self.uri()}: bucket {self.bucket!r} does not exist; create it first") from None
            raise self._wrap(exc, f"reading {key}") from None
        return r["Body"].read(), r["ETag"]

    def put(self, key: str, data: bytes, if_none_match: bool = False, if_match: str | None = None) -> str:
        kw: dict[str, Any] = {}
        if if_none_match:
            kw["IfNoneMatch"] = "*"
        if if_match is not None:
            kw["IfMatch"] = if_match
        for attempt in range(5):
            try:
                r = self.s3.put_object(Bucket=self.bucket, Key=self._k(key), Body=data, **kw)
                return str(r["ETag"])
            except self._ClientError as exc:
                code = self._code(exc)
                if code in ("PreconditionFailed", "412"):
                    raise PreconditionFailed(key) from None
                if code == "ConditionalRequestConflict" and attempt < 4:  # S3: a concurrent conditional write; retry
                    time.sleep(0.05 * (attempt + 1))
                    continue
                if code == "NoSuchBucket":
                    raise StoreError(f"{self.uri()}: bucket {self.bucket!r} does not exist; create it first") from None
                raise self._wrap(exc, f"writing {key}") from None
        raise PreconditionFailed(key)

    def upload(self, key: str, path: Path) -> None:
        try:
            self.s3.upload_file(str(path), self.bucket, self._k(key))
        except self._ClientError as exc:
            raise self._wrap(exc, f"uploading {key}") from None

    def _pages(self, prefix: str, delimiter: str | None = None) -> Iterator[dict[str, Any]]:
        kw: dict[str, Any] = {"Bucket": self.bucket, "Prefix": self._k(prefix) if prefix else (f"{self.prefix}/" if self.prefix else "")}
        if delimiter:
            kw["Delimiter"] = delimiter
        try:
            yield from self.s3.get_paginator("list_objects_v2").paginate(**kw)
        except self._ClientError as exc:
            if self._code(exc) == "NoSuchBucket":
                raise StoreError(f"{self.uri()}: bucket {self.bucket!r} does not exist; create it first") from None
            raise self._wrap(exc, "listing") from None

    def list(self, prefix: str) -> Iterator[ObjInfo]:
        cut = len(self.prefix) + 1 if self.prefix else 0
        for page in self._pages(prefix):
            for o in page.get("Contents", []):
                lm: datetime = o["LastModified"]
                yield ObjInfo(o["Key"][cut:], int(o["Size"]), lm.timestamp(), o.get("ETag"))

    def list_dirs(self, prefix: str) -> list[str]:
        out = []
        for page in self._pages(prefix, delimiter="/"):
            for p in page.get("CommonPrefixes", []):
                out.append(p["Prefix"].rstrip("/").rsplit("/", 1)[-1])
        return sorted(out)

    def delete(self, keys: list[str]) -> None:
        for i in range(0, len(keys), 1000):
            chunk = keys[i : i + 1000]
            if not chunk:
                continue
            try:
                self.s3.delete_objects(
                    Bucket=self.bucket, Delete={"Objects": [{"Key": self._k(k)} for k in chunk], "Quiet": True}
                )
            except self._ClientError as exc:
                raise self._wrap(exc, "deleting") from None

    def list_uploads(self, prefix: str) -> Iterator[UploadInfo]:
        # a writer killed in the middle of upload_file's multipart upload leaves its parts on the
        # server, stored and billed, reachable only through this listing
        cut = len(self.prefix) + 1 if self.prefix else 0
        kw: dict[str, Any] = {"Bucket": self.bucket, "Prefix": self._k(prefix) if prefix else (f"{self.prefix}/" if self.prefix else "")}
        try:
            for page in self.s3.get_paginator("list_multipart_uploads").paginate(**kw):
                for u in page.get("Uploads", []):
                    started: datetime = u["Initiated"]
                    yield UploadInfo(u["Key"][cut:], u["UploadId"], started.timestamp())
        except self._ClientError as exc:
            raise self._wrap(exc, "listing unfinished uploads") from None

    def abort_upload(self, key: str, upload_id: str) -> None:
        try:
            self.s3.abort_multipart_upload(Bucket=self.bucket, Key=self._k(key), UploadId=upload_id)
        except self._ClientError as exc:
            if self._code(exc) != "NoSuchUpload":  # finished or aborted since the listing
                raise self._wrap(exc, f"aborting the upload of {key}") from None

    def read_chunks(self, key: str) -> Iterator[bytes]:
        try:
            body = self.s3.get_object(Bucket=self.bucket, Key=self._k(key))["Body"]
        except self._ClientError as exc:
            raise self._wrap(exc, f"reading {key}") from None
        yield from body.iter_chunks(8 << 20)

    def copy(self, src: str, dst: str) -> None:
        try:
            self.s3.copy_object(Bucket=self.bucket, Key=self._k(dst), CopySource={"Bucket": self.bucket, "Key": self._k(src)})
        except self._ClientError as exc:
            raise self._wrap(exc, f"copying {src}") from None
