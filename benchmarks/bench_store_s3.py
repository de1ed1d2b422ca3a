"""Store benchmark: a local directory vs S3 through moto (an emulator on loopback, not AWS).

Prints figures, asserts nothing. For each store: the latency of one whole
commit (lock, stage, write, publish, unlock) for a small and a larger entry,
a lookup (``get`` with its quick check), a full read, and ``verify``. The
emulator answers from memory on this machine, so the S3 figures are
per-request overheads of the client and protocol (no network, no disk);
real S3 adds 10-30 ms per request in-region.

    .venv/bin/python benchmarks/bench_store_s3.py [--repeat 20] [--big-mb 32]
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _median_ms(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times), min(times)


def bench(store, label: str, repeat: int, big_mb: int) -> None:  # type: ignore[no-untyped-def]
    import pyarrow as pa

    from schemas.table import TableSchema

    schema = TableSchema("bench", 1, pa.schema([("i", pa.int64()), ("blob", pa.binary())]))
    small = pa.RecordBatch.from_pydict({"i": list(range(1000)), "blob": [b"x" * 8] * 1000}, schema=schema.arrow)
    rows = max(1, big_mb * 1024 // 64)
    big = pa.RecordBatch.from_pydict({"i": list(range(rows)), "blob": [os.urandom(64 * 1024)[:64 * 1024] for _ in range(rows)]}, schema=schema.arrow)
    store._ensure()
    keys: list[str] = []

    def commit(batch: pa.RecordBatch) -> Callable[[], None]:
        def go() -> None:
            key = uuid.uuid4().hex + uuid.uuid4().hex
            keys.append(key)
            with store.lock(key):
                staging = store.new_staging(key)
                writer = store.open_writer(staging, schema, {"stage": "bench", "key": key})
                writer.write(batch, "bench")
                store.commit(staging, writer, {"key": key, "stage": "bench", "config": {}, "inputs": {}})
        return go

    med, best = _median_ms(commit(small), repeat)
    print(f"{label:>22}: commit, 1000 rows ({small.nbytes // 1024} KiB): median {med:7.1f} ms (best {best:.1f})")
    k = keys[-1]
    med, best = _median_ms(lambda: store.get("bench", k), repeat)
    print(f"{label:>22}: lookup (get + quick check):     median {med:7.2f} ms (best {best:.2f})")
    med, best = _median_ms(lambda: store.get("bench", k).read(), repeat)
    print(f"{label:>22}: get + read, 1000 rows:         median {med:7.2f} ms (best {best:.2f})")
    n_big = max(3, repeat // 5)
    med, best = _median_ms(commit(big), n_big)
    print(f"{label:>22}: commit, {big.nbytes >> 20} MiB entry:           median {med:7.1f} ms (best {best:.1f}; {big.nbytes / 2**20 / (med / 1000):.0f} MiB/s)")
    kb = keys[-1]
    med, _ = _median_ms(lambda: store.get("bench", kb).read(), n_big)
    print(f"{label:>22}: read {big.nbytes >> 20} MiB entry:              median {med:7.1f} ms ({big.nbytes / 2**20 / (med / 1000):.0f} MiB/s)")
    entry = store.get("bench", kb)
    med, _ = _median_ms(lambda: store.verify(entry), n_big)
    print(f"{label:>22}: verify {big.nbytes >> 20} MiB entry:            median {med:7.1f} ms")
    t0 = time.perf_counter()
    n = sum(1 for _ in store.iter_entries("bench"))
    print(f"{label:>22}: iter_entries ({n} entries):      {(time.perf_counter() - t0) * 1000:7.1f} ms")
    with store.lease(keys, holder="bench") as lease:
        med, _ = _median_ms(lease.renew, repeat)
    print(f"{label:>22}: lease renewal ({len(keys)} keys):       median {med:7.2f} ms")


def bench_cli(artifacts: str, label: str, env: dict[str, str]) -> None:
    """The real CLI on the toy stages of tests/toy_stages.py: cold `run toy` (9 entries), then cached."""
    import subprocess

    from tests.conftest import TOY_CONFIG

    proj = Path(tempfile.mkdtemp(prefix="bench-toy-"))
    (proj / "data").mkdir()
    (proj / "data" / "a.txt").write_text("\n".join(str(i) for i in range(100)))
    (proj / "data" / "b1.txt").write_text("\n".join(str(i) for i in range(7)))
    (proj / "data" / "b2.txt").write_text("\n".join(str(-i) for i in range(9)))
    (proj / "hyperdcm.toml").write_text(TOY_CONFIG)
    full_env = {**os.environ, **env, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "cli.app", "--artifacts", artifacts, "run", "toy"]
    for what in ("cold", "cached", "cached"):
        t0 = time.perf_counter()
        out = subprocess.run(cmd, cwd=proj, env=full_env, capture_output=True, text=True, check=True).stdout.strip()
        print(f"{label:>22}: CLI `run toy` {what:>6}: {time.perf_counter() - t0:6.2f} s  ({out.split(';')[0]})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--big-mb", type=int, default=32)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-s3-"))
    os.environ["HYPERDCM_STATE_DIR"] = str(work / "state")
    from pipeline.store import ArtifactStore

    bench_cli(str(work / "cli-local"), "local, flock", {})
    bench(ArtifactStore(work / "local-flock"), "local, flock", args.repeat, args.big_mb)
    bench(ArtifactStore(work / "local-soft", lock_mode="soft"), "local, soft lock", args.repeat, args.big_mb)
    try:
        import boto3
        from moto.server import ThreadedMotoServer
    except ImportError:
        print("moto/boto3 not installed: S3 figures skipped (pip install 'moto[server]')")
        return
    os.environ.update(AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1", AWS_EC2_METADATA_DISABLED="true")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    try:
        boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1").create_bucket(Bucket="bench")
        bench(ArtifactStore("s3://bench/store", s3_endpoint=endpoint), "S3 (moto, loopback)", args.repeat, args.big_mb)
        bench_cli("s3://bench/cli", "S3 (moto, loopback)", {"HYPERDCM_S3_ENDPOINT": endpoint})
    finally:
        server.stop()


if __name__ == "__main__":
    main()
