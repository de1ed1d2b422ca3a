"""What would a centre refresh in a second process buy? The cluster memory's refresh beside the next training step, without the GIL.

    .venv/bin/python benchmarks/bench_refresh_process.py [--scene A] [--pairs 80]    # in a demo project

The memory's insertion costs about 2 % of a training step in a stage's first
epoch, most of it the centre refresh (``benchmarks/bench_train.py``). On a
second thread the refresh gains nothing: both threads need Python's GIL. This
measures the option the README names next, which the trainer does not use: the
decisions on the step's thread, then the refresh in a separate process that
shares the memory's arrays (``multiprocessing.shared_memory``) and runs
:meth:`continual.cluster_memory.ClusterMemory._refresh` on them while the next
step runs; the trainer's process waits for its answer before the next insertion.

Steps come in pairs, in alternating order, on one model: one after the
trainer's in-step insertion, one after the decisions and the hand-over to the
other process. The option's cost is its time on the step's thread (decisions,
the send, any wait) plus what the step beside the refresh takes longer than
its pair (the two processes share caches and memory bandwidth). Printed: the
medians, a 95 % bootstrap interval for the option's, and whether the memory
refreshed by the other process equals an in-process reference fed the same
batches, bit for bit.
"""

from __future__ import annotations

import argparse
import copy
import sys
from multiprocessing import get_context, shared_memory
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling bench_train.py

ARRAYS = ("emb", "sizes", "centres", "centre_dist")  # what the refresh reads and writes


def refresh_worker(conn, names: list[str], layouts: list[tuple], params: tuple) -> None:
    """The other process: the memory's refresh on the shared arrays, one cluster list per message (None ends it)."""
    from continual.cluster_memory import ClusterMemory

    blocks = [shared_memory.SharedMemory(name=n) for n in names]
    mem = ClusterMemory(*params)
    for name, block, (shape, dtype) in zip(ARRAYS, blocks, layouts):
        setattr(mem, name, np.ndarray(shape, dtype=dtype, buffer=block.buf))
    mem.dim = mem.emb.shape[2]
    while (clusters := conn.recv()) is not None:
        try:
            mem._refresh(clusters)
        except Exception as exc:  # reported to the trainer's process, which raises it
            conn.send(f"{type(exc).__name__}: {exc}")
        else:
            conn.send(None)
    for block in blocks:
        block.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="A")
    ap.add_argument("--pairs", type=int, default=80)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from bench_train import full_memory, paired_offload_steps, print_offload

    from cli.session import Session

    runner = Session().runner()
    mem, x, samples = full_memory(runner, args.scene)
    reference = copy.deepcopy(mem)
    blocks = []
    for name in ARRAYS:
        a = getattr(mem, name)
        block = shared_memory.SharedMemory(create=True, size=a.nbytes)
        shared = np.ndarray(a.shape, dtype=a.dtype, buffer=block.buf)
        shared[...] = a
        setattr(mem, name, shared)
        blocks.append(block)
    params = (mem.max_clusters, mem.capacity, mem.tau, mem.geometry, mem.curvature, mem.karcher_iters, mem.budget)
    ctx = get_context("spawn")
    here, there = ctx.Pipe()
    worker = ctx.Process(target=refresh_worker, args=(there, [b.name for b in blocks], [(getattr(mem, n).shape, getattr(mem, n).dtype) for n in ARRAYS], params), daemon=True)
    worker.start()
    there.close()  # the worker's end: a dead worker then ends recv() with EOFError instead of a hang

    def hand_over(memory) -> bool:
        pending = sorted(memory._pending)  # empty when the batch changed nothing (all rejected)
        memory._pending.clear()
        if pending:
            here.send(pending)
        return bool(pending)

    def wait(sent: bool) -> None:
        problem = here.recv() if sent else None  # done long before: the wait the next insertion would make
        if problem is not None:
            raise RuntimeError(f"the refresh process failed: {problem}")

    try:
        times = paired_offload_steps(
            runner, args.scene, mem, x, samples, args.pairs, hand_over, wait,
            after=lambda rows: reference.insert_many(x[rows], samples[rows]),
        )
        same = all(np.array_equal(getattr(mem, n), getattr(reference, n)) for n in ARRAYS)
        here.send(None)
        worker.join(10)
    finally:
        for block in blocks:
            block.close()
            block.unlink()
    print(f"scene {args.scene}, {args.pairs} pairs of steps (wall time)")
    print_offload("refresh in a second process", times)
    print(f"  the other process's centres and distances equal the in-process reference's bit for bit: {same}")


if __name__ == "__main__":
    main()
