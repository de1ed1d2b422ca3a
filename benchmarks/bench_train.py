"""Training benchmarks on a project's extracted scenes (the demo: `hyperdcm-pipe demo` first).

Prints three things:

1. **Pipeline overhead**: optimizer steps/s of the trainer's loop (``cpu``
   preset, method ``none``: sample drawing, batch assembly from the uint8
   caches, loss, AdamW, LR schedule, EMA, hooks, bookkeeping) against a bare
   PyTorch loop (forward, backward, AdamW step) over the same model size and
   the same, pre-assembled batches. Rounds run the two in ABBA order so
   machine load affects both alike; the median overhead over rounds is
   reported with its quartiles and range. Both loops are timed by the
   process's CPU time (``--clock cpu``, the default: one thread, so other
   processes on the machine inflate it far less than wall time) or by wall
   time (``--clock wall``); the trainer's own timer reads the same clock.
   A second figure needs no second loop: within each trainer run, the time
   spent outside the bare loop's calls (the model's loss, backward,
   ``zero_grad`` and the AdamW step, timed where the trainer makes them) over
   the time inside them. Both shares come from the same seconds, so a
   machine that runs slower for a while slows them alike; on a shared VM the
   two-loop figure's rounds scatter by tens of percent, this one's far less.
2. **Memory cost per step**: insertion of the current batch into the cluster
   memory (hyp settings, real ``project`` embeddings; its centre refresh
   apart) and the replay draw, per step (median over five passes), against
   the measured step time; then the insertion between real training steps,
   as the trainer pays it (colder caches), beside the option of a centre
   refresh on a second thread; also the reservoir's.
3. **Per-stage wall time, hyp vs joint**: the trainer's ``stage_seconds`` per
   stage (runs are cached in the store: a finished run is read back, not retrained).

Usage (from the project directory)::

    python benchmarks/bench_train.py [--scenes A,B,C,D,E] [--epochs 12] [--skip-stages]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import types
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def epoch_batches(runner, scene: str):
    """(inputs, samples, assembler, one epoch of the trainer's batches) of ``scene``, cpu preset."""
    import numpy as np

    from policies.nomad.config import preset
    from training.data import BatchAssembler, load_scene, resolve_inputs
    from training.samples import draw_train_samples

    cfg = preset("cpu")
    inputs = resolve_inputs(runner, [scene], None)
    frames, _ = load_scene(inputs[scene], 0, cfg, {})
    asm = BatchAssembler(cfg)
    asm.add_scene(frames)
    rng = np.random.default_rng(0)
    samples = draw_train_samples(frames, cfg, rng)
    b = cfg.batch_size
    # the trainer's batches of one epoch, the last one partial as in the trainer: a bare loop of full
    # batches only would do more work per step and flatter the trainer
    batches = [asm.assemble(samples[i : i + b], rng.random(len(samples[i : i + b])) < 0.5) for i in range(0, len(samples), b)]
    return inputs, samples, asm, batches


def bare_step(cfg):
    """A fresh seeded model and the bare loop's step on it (forward, loss, backward, AdamW)."""
    import torch

    from policies.nomad.diffusion import NomadDiffusion, nomad_optimizer
    from policies.nomad.model import NomadPolicy

    torch.manual_seed(0)
    model = NomadPolicy(cfg).train()
    opt = nomad_optimizer(model, cfg)  # the trainer's optimizer
    gen = torch.Generator().manual_seed(0)
    diff = NomadDiffusion(cfg)

    def step(batch) -> None:
        out = diff.loss(model, batch, gen)
        opt.zero_grad(set_to_none=True)
        out.total.backward()
        opt.step()

    return step


def bench_overhead(runner, scene: str, rounds: int, steps: int, clock=time.perf_counter) -> float:
    import numpy as np
    import torch

    from continual.base import ContinualConfig
    from continual.registry import make_method
    from policies.nomad.config import preset
    from policies.nomad.model import NomadPolicy

    cfg = preset("cpu")
    inputs, samples, asm, batches = epoch_batches(runner, scene)
    rng = np.random.default_rng(0)
    b = cfg.batch_size

    epochs = max(1, round(steps / max(1, len(batches))))
    n_steps = epochs * len(batches)  # the trainer's step count

    def bare() -> float:
        step = bare_step(cfg)
        t0 = clock()  # first steps included, as in the trainer's stage time
        for k in range(n_steps):
            step(batches[k % len(batches)])
        return n_steps / (clock() - t0)

    def pipeline() -> float:
        import tempfile

        from training.config import TrainConfig
        from training.run_dir import RunDir, RunSpec
        from training.trainer import SequentialTrainer

        with tempfile.TemporaryDirectory() as tmp:
            spec = RunSpec("none", (scene,), "cpu", 0, cfg.to_dict(), {}, {})
            rd = RunDir(Path(tmp) / "run")
            rd.checkpoints.mkdir(parents=True)
            mcfg = ContinualConfig()
            tr = SequentialTrainer(spec, rd, inputs, cfg, TrainConfig(epochs_per_scene=epochs, checkpoint_every_epochs=0, eval_cases=1), mcfg, make_method("none", mcfg, 0))
            # the bare loop's work inside the trainer, timed where it happens: loss, backward, zero_grad, AdamW step
            core = [0.0]

            def timed(f):
                def call(*a, **k):
                    t0 = clock()
                    try:
                        return f(*a, **k)
                    finally:
                        core[0] += clock() - t0
                return call

            tr.diffusion.loss = timed(tr.diffusion.loss)
            for name in ("step", "zero_grad"):  # bound methods still: the LR scheduler wraps step through __func__
                setattr(tr.optimizer, name, types.MethodType(timed(getattr(type(tr.optimizer), name)), tr.optimizer))
            real_clock, real_backward = time.perf_counter, torch.Tensor.backward
            time.perf_counter = clock  # the trainer's stage timer reads the bare loop's clock
            torch.Tensor.backward = timed(real_backward)
            try:
                row = tr.run()[0]
            finally:
                time.perf_counter, torch.Tensor.backward = real_clock, real_backward
            # the whole training loop of the stage: epoch set-up, steps, hooks (no eval, no checkpoint write)
            within.append(row["stage_seconds"] / core[0] - 1)
            return row["stage_steps"] / row["stage_seconds"]

    within: list[float] = []  # per trainer run: its time outside the bare loop's calls, over the time inside them
    bare(), pipeline()  # warm-up, not counted: the first loop of a process runs slow (allocator, caches)
    within.clear()
    bare_rates, pipe_rates, overheads = [], [], []
    for r in range(rounds):
        # ABBA order: a load change during a round weighs on both loops alike over two rounds
        if r % 2 == 0:
            bare_rates.append(bare())
            pipe_rates.append(pipeline())
        else:
            pipe_rates.append(pipeline())
            bare_rates.append(bare())
        overheads.append(1 - pipe_rates[-1] / bare_rates[-1])
        print(f"  round {r + 1}: bare {bare_rates[-1]:.2f} steps/s, pipeline {pipe_rates[-1]:.2f} steps/s, "
              f"overhead {100 * overheads[-1]:.1f}% (load {_load()})", flush=True)
    bm, pm = statistics.median(bare_rates), statistics.median(pipe_rates)
    q1, _, q3 = statistics.quantiles(overheads, n=4) if len(overheads) > 1 else (overheads[0],) * 3
    print(f"cpu preset, batch {b}, 1 thread: bare loop {bm:.2f} steps/s, trainer loop {pm:.2f} steps/s, "
          f"overhead median over {rounds} rounds {100 * statistics.median(overheads):.1f}% "
          f"(quartiles {100 * q1:.1f}-{100 * q3:.1f}%, range {100 * min(overheads):.1f}-{100 * max(overheads):.1f}%)")
    w1, wm, w3 = statistics.quantiles(within, n=4) if len(within) > 1 else (within[0],) * 3
    print(f"  within the trainer's runs (its time outside loss, backward, zero_grad and AdamW step, over the time inside them; "
          f"both in the same seconds, so machine load cancels): median {100 * statistics.median(within):.1f}% "
          f"(quartiles {100 * w1:.1f}-{100 * w3:.1f}%, range {100 * min(within):.1f}-{100 * max(within):.1f}%)")
    # where the trainer's extra time goes, measured directly
    model = NomadPolicy(cfg)
    from policies.nomad.ema import EmaWeights

    ema = EmaWeights(model, cfg.ema_power, cfg.ema_max_decay)

    def per_call(f, n: int = 50) -> float:
        f()
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        return (time.perf_counter() - t0) / n

    t_asm = per_call(lambda: asm.assemble(samples[:b], rng.random(b) < 0.5))
    t_ema = per_call(lambda: ema.step(model))
    step = 1.0 / bm
    print(f"  per step: batch assembly {1000 * t_asm:.2f} ms ({100 * t_asm / step:.1f}%), EMA {1000 * t_ema:.2f} ms "
          f"({100 * t_ema / step:.1f}%) of a {1000 * step:.0f} ms bare step")
    return 1.0 / pm


def full_memory(runner, scene: str):
    """(the hyp method's cluster memory filled with 3 passes over ``scene``'s first-epoch batches, their embeddings, their samples).

    Three scenes' worth, so the clusters are full as in later stages; real ``project`` embeddings, the
    method's defaults (C = 10, M = 128, 5 Karcher iterations).
    """
    import numpy as np

    from continual.base import ContinualConfig
    from continual.cluster_memory import ClusterMemory
    from policies.nomad.config import preset
    from training.data import load_scene, resolve_inputs
    from training.samples import draw_train_samples

    cfg = preset("cpu")
    mcfg = ContinualConfig()
    inputs = resolve_inputs(runner, [scene], "project")
    frames, emb = load_scene(inputs[scene], 0, cfg, {}, "ball")
    assert emb is not None and frames.anchors is not None
    samples = draw_train_samples(frames, cfg, np.random.default_rng(0))
    x = emb[frames.anchors["train"].rows[samples["anchor"]]]
    curv = float(inputs[scene].embeddings[0].manifest.get("config", {}).get("curvature", 1.0))
    mem = ClusterMemory(mcfg.clusters, mcfg.memory_size // mcfg.clusters, mcfg.tau_hyp, "poincare", curv, mcfg.karcher_iters)
    for _ in range(3):
        mem.insert_many(x + 0.0, samples)
    return mem, x, samples


def bench_memory(runner, scene: str, step_seconds: float) -> None:
    import copy

    import numpy as np

    from continual.base import ContinualConfig
    from continual.reservoir import ReservoirBuffer
    from policies.nomad.config import preset

    cfg = preset("cpu")
    mcfg = ContinualConfig()
    mem, x, samples = full_memory(runner, scene)
    b = cfg.batch_size
    n_replay = round(mcfg.replay_ratio * b)
    rng = np.random.default_rng(0)
    ins, refresh, draw = [], [], []
    for _ in range(5):  # the same batches five times over, on fresh copies of the full memory: medians
        trial = copy.deepcopy(mem)
        for k in range(len(samples) // b):
            sl = slice(k * b, (k + 1) * b)
            t0 = time.perf_counter()
            trial._insert_batch(x[sl], samples[sl])  # insert_many(refresh="batch"), its two parts timed apart
            t1 = time.perf_counter()
            trial.refresh_pending()
            t2 = time.perf_counter()
            trial.sample(n_replay, rng)
            draw.append(time.perf_counter() - t2)
            ins.append(t2 - t0)
            refresh.append(t2 - t1)
    res = ReservoirBuffer(mcfg.memory_size, 0)
    res.add(np.concatenate([samples] * 4))
    rins, rdraw = [], []
    for k in range(len(samples) // b):
        t0 = time.perf_counter()
        res.add(samples[k * b : (k + 1) * b])
        rins.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        res.sample(n_replay)
        rdraw.append(time.perf_counter() - t0)
    ms = 1000.0
    i_m, d_m = statistics.median(ins), statistics.median(draw)
    from training.launch import DEFAULT_EPOCHS

    epochs = DEFAULT_EPOCHS["cpu"]
    print(f"cluster memory (C={mcfg.clusters}, M={mcfg.memory_size // mcfg.clusters}, {x.shape[1]}-d, {mcfg.karcher_iters} Karcher it.), per step of {b} + {n_replay}:")
    print(f"  insert {i_m * ms:.2f} ms (of which the centre refresh {statistics.median(refresh) * ms:.2f} ms), replay draw {d_m * ms:.3f} ms; step {step_seconds * ms:.0f} ms")
    print(f"  first epoch (insert + draw): {100 * (i_m + d_m) / step_seconds:.2f}% of a step; later epochs (draw): {100 * d_m / step_seconds:.3f}%; "
          f"averaged over {epochs} epochs: {100 * (i_m / epochs + d_m) / step_seconds:.2f}%")
    bench_memory_in_steps(runner, scene, mem, x, samples)
    print(f"reservoir: insert {statistics.median(rins) * ms:.3f} ms, draw {statistics.median(rdraw) * ms:.3f} ms per step")


def paired_offload_steps(runner, scene: str, mem, x, samples, pairs: int, hand_over, wait, after=None) -> dict[str, list[float]]:
    """Pairs of real training steps, one after the trainer's in-step insertion and one with the centre refresh handed off.

    Each step is the bare loop's (forward, loss, backward, AdamW; one torch thread, as the
    trainer runs) after the insertion of a batch into ``mem``, as the trainer's hook does in a
    stage's first epoch; the step has just swept the model's tens of MiB through the caches, so
    the memory's arrays are as cold as in a training run. In the handed-off step the decisions run
    on the step's thread, then ``hand_over(mem)`` starts the refresh elsewhere and returns a token
    that ``wait(token)`` waits on after the step (timed: the wait the next insertion would make).
    ``after(rows)``, if given, is called after each step with the batch's rows. The pair's two
    steps alternate in order, so that load drifting over seconds on a shared VM weighs on both
    alike. Returns the seconds: ``in_step`` (the insertion), ``handed`` (decisions, hand-over and
    wait), ``step_after`` and ``step_beside`` (the step beside the handed-off refresh).
    """
    from policies.nomad.config import preset

    cfg = preset("cpu")
    _, _, _, batches = epoch_batches(runner, scene)
    b = cfg.batch_size
    per_epoch = min(len(batches), len(samples) // b)
    step = bare_step(cfg)
    times: dict[str, list[float]] = {"in_step": [], "handed": [], "step_after": [], "step_beside": []}
    step(batches[0])  # warm-up
    k = 0
    for p in range(pairs):
        for handed in (False, True) if p % 2 == 0 else (True, False):
            rows = slice((k % per_epoch) * b, (k % per_epoch + 1) * b)
            t0 = time.perf_counter()
            if handed:
                mem._insert_batch(x[rows], samples[rows])
                token = hand_over(mem)
            else:
                mem.insert_many(x[rows], samples[rows])  # the trainer's call: decisions, then the refresh
            t1 = time.perf_counter()
            step(batches[k % per_epoch])
            t2 = time.perf_counter()
            if handed:
                wait(token)
                times["handed"].append(t1 - t0 + time.perf_counter() - t2)
                times["step_beside"].append(t2 - t1)
            else:
                times["in_step"].append(t1 - t0)
                times["step_after"].append(t2 - t1)
            if after is not None:
                after(rows)
            k += 1
    return times


def print_offload(label: str, times: dict[str, list[float]]) -> None:
    """The in-step insertion and the handed-off refresh's cost (its thread's time + the step beside it), % of a step."""
    import numpy as np

    st = statistics.median(times["step_after"])
    q1, med, q3 = statistics.quantiles(times["in_step"], n=4)
    print(f"  between real training steps ({len(times['in_step'])} steps of {st * 1000:.1f} ms): insert {med * 1000:.2f} ms "
          f"(quartiles {q1 * 1000:.2f}-{q3 * 1000:.2f}) = {100 * med / st:.2f}% of a step")
    beside = np.array(times["step_beside"]) - np.array(times["step_after"])
    cost = np.array(times["handed"]) + beside
    rng = np.random.default_rng(0)
    lo, hi = np.percentile([np.median(rng.choice(cost, len(cost))) for _ in range(2000)], [2.5, 97.5])
    print(f"  {label} (not adopted): on the step's thread {np.median(times['handed']) * 1000:.2f} ms, the step beside "
          f"the refresh {np.median(beside) * 1000:+.2f} ms; together {np.median(cost) * 1000:.2f} ms = {100 * np.median(cost) / st:.2f}% "
          f"of a step (95% bootstrap CI of the median {100 * lo / st:.2f}-{100 * hi / st:.2f}%)")


def bench_memory_in_steps(runner, scene: str, full_memory, x, samples, pairs: int = 60) -> None:
    """The insertion between real training steps, and the refresh on a second thread beside the next step instead.

    See :func:`paired_offload_steps`. The thread's cost includes what the step beside the
    refresh takes longer than its pair: the threads share Python's GIL.
    """
    import copy
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1) as thread:
        times = paired_offload_steps(
            runner, scene, copy.deepcopy(full_memory), x, samples, pairs,
            hand_over=lambda mem: thread.submit(mem.refresh_pending), wait=lambda future: future.result(),
        )
    print_offload("the refresh on a second thread instead", times)


def bench_stages(runner, scenes: list[str], epochs: int) -> None:
    from training.launch import prepare

    tables = {}
    for method in ("hyp", "joint"):
        prepared = prepare(runner, method, scenes, "cpu", epochs, 0, log=None)
        rows = prepared.trainer.run()
        tables[method] = {int(r["stage"]): (r["stage_seconds"], r["stage_steps"]) for r in rows}
    print(f"per-stage training time, cpu preset, {epochs} epochs per scene (seconds / optimizer steps):")
    print(f"{'stage':<8}{'hyp':>16}{'joint':>16}")
    for s in sorted(tables["hyp"]):
        h, j = tables["hyp"][s], tables["joint"][s]
        print(f"1~{scenes[s - 1]:<6}{h[0]:>10.1f}s {h[1]:>4d}{j[0]:>10.1f}s {j[1]:>4d}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="A,B,C,D,E")
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--skip-stages", action="store_true")
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu", help="time the loops by process CPU time or wall time")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from cli.session import Session

    runner = Session().runner()
    scenes = a.scenes.split(",")
    print(f"load average {_load()} (other processes on this machine slow every number alike)")
    clock = time.process_time if a.clock == "cpu" else time.perf_counter
    print(f"clock: {a.clock}")
    step_s = bench_overhead(runner, scenes[0], a.rounds, a.steps, clock)
    bench_memory(runner, scenes[0], step_s)
    if not a.skip_stages:
        bench_stages(runner, scenes, a.epochs)


if __name__ == "__main__":
    main()
