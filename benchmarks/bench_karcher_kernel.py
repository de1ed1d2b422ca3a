"""What would a compiled kernel buy for the cluster memory's centre refresh? numba against the NumPy refresh, same inputs.

    pip install numba          # not a dependency of the project: this measures the option
    .venv/bin/python benchmarks/bench_karcher_kernel.py [--repeats 200]

The refresh (:meth:`continual.cluster_memory.ClusterMemory._refresh`) is the
Karcher mean of each changed cluster by ``karcher_iters`` = 5 Lou iterations
from the Euclidean mean (:meth:`hyperbolic.PoincareBall.karcher_means_array`)
plus every member's d_H to its new centre
(:meth:`hyperbolic.PoincareBall.dist_array_grouped`). It is most of the
memory's cost per training step, and at this size NumPy's per-call overhead
is most of the refresh. This writes the same computation as one loop nest,
compiled by numba twice: with its default floating-point semantics (no
reassociation: each sum in source order) and with ``fastmath`` (sums
reassociated into SIMD lanes, so the rounding may depend on the CPU's vector
width: two machines may differ in the last bits, and a memory decision at a
near-tie with them).

Printed per cluster layout (128-d points scattered about a centre each,
inside the ball): the median and best time of each over ``--repeats``
calls, 7 rounds, and the largest difference of the centres and distances from
the NumPy refresh. Compile time is excluded (numba compiles on first call).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hyperbolic.ball import PoincareBall  # noqa: E402

#: cluster sizes: the study's scene A after its first epoch (4 clusters), three uneven ones, ten full ones
LAYOUTS = {"scene A, 4 clusters": (100, 150, 150, 193), "3 uneven": (150, 300, 450), "10 full": (128,) * 10}


def refresh(p: np.ndarray, starts: np.ndarray, sizes: np.ndarray, iters: int, mu_out: np.ndarray, dist_out: np.ndarray) -> None:
    """Lou's fixed-point Karcher mean per group (c = 1, unit weights, from the Euclidean mean), then d_H to it."""
    n, d = p.shape
    p_sq = np.empty(n)
    for i in range(n):
        acc = 0.0
        for k in range(d):
            acc += p[i, k] * p[i, k]
        p_sq[i] = acc
    b = np.empty(d)
    for g in range(len(sizes)):
        a, m = starts[g], sizes[g]
        mu = np.zeros(d)
        for i in range(a, a + m):
            for k in range(d):
                mu[k] += p[i, k]
        for k in range(d):
            mu[k] /= m
        for _ in range(iters):
            mu_sq = 0.0
            for k in range(d):
                mu_sq += mu[k] * mu[k]
                b[k] = 0.0
            s = 0.0
            for i in range(a, a + m):
                pm = 0.0
                for k in range(d):
                    pm += p[i, k] * mu[k]
                y = max(p_sq[i] - 2.0 * pm + mu_sq, 0.0) / ((1.0 - p_sq[i]) * (1.0 - mu_sq))
                if y > 1e-12:
                    root = math.sqrt(y * y + y)
                    gy = 2.0 * math.log1p(2.0 * (y + root)) / root  # g(y) = 2 arcosh(1 + 2y) / sqrt(y^2 + y)
                else:
                    gy = 4.0 - 8.0 * y / 3.0
                alpha = gy / (1.0 - p_sq[i])
                for k in range(d):
                    b[k] += alpha * p[i, k]
                s += alpha * (1.0 + p_sq[i])
            b_sq = 0.0
            for k in range(d):
                b_sq += b[k] * b[k]
            f = 2.0 / (s + math.sqrt(max(s * s - 4.0 * b_sq, 0.0)))  # Lou et al. (2020): mu = 2 b / (s + sqrt(s^2 - 4|b|^2))
            for k in range(d):
                mu[k] = f * b[k]
        mu_sq = 0.0
        for k in range(d):
            mu_sq += mu[k] * mu[k]
            mu_out[g, k] = mu[k]
        for i in range(a, a + m):
            acc = 0.0
            for k in range(d):
                t = p[i, k] - mu[k]
                acc += t * t
            delta = 2.0 * acc / ((1.0 - p_sq[i]) * (1.0 - mu_sq))
            dist_out[i] = math.log1p(delta + math.sqrt(delta * (delta + 2.0)))  # d_H = arcosh(1 + delta)


def clusters(sizes: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    x = np.concatenate([rng.normal(size=128) * 0.05 + rng.normal(size=(n, 128)) * 0.04 for n in sizes])
    return x / (1.0 + np.linalg.norm(x, axis=1, keepdims=True)) * 0.9


def timed(f: Callable[[], object], repeats: int) -> tuple[float, float]:
    rounds = []
    for _ in range(7):
        t = time.perf_counter()
        for _ in range(repeats):
            f()
        rounds.append((time.perf_counter() - t) / repeats)
    return 1e3 * float(np.median(rounds)), 1e3 * min(rounds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200, help="calls per timing round")
    args = ap.parse_args()
    try:
        import numba
    except ImportError:
        sys.exit("this benchmark measures an option the project does not depend on: `pip install numba` first")
    kernels = {"numba": numba.njit(fastmath=False)(refresh), "numba fastmath": numba.njit(fastmath=True)(refresh)}
    ball, rng, iters = PoincareBall(1.0), np.random.default_rng(0), 5
    print(f"numba {numba.__version__}, numpy {np.__version__}; {iters} Lou iterations + distances, 128-d")
    for name, layout in LAYOUTS.items():
        sizes = np.array(layout)
        x, starts = clusters(layout, rng), np.cumsum(sizes) - sizes

        def numpy_refresh() -> tuple[np.ndarray, np.ndarray]:
            mu = ball.karcher_means_array(x, sizes, max_iter=iters)[0]
            return mu, ball.dist_array_grouped(x, mu, sizes)

        mu_ref, dist_ref = numpy_refresh()
        med, best = timed(numpy_refresh, args.repeats)
        print(f"{name} ({int(sizes.sum())} points): NumPy {med:.3f} ms median ({best:.3f} best)")
        for label, kernel in kernels.items():
            mu, dist = np.empty((len(sizes), 128)), np.empty(len(x))
            kernel(x, starts, sizes, iters, mu, dist)  # compiles
            med, best = timed(lambda: kernel(x, starts, sizes, iters, mu, dist), args.repeats)  # noqa: B023
            print(
                f"    {label:15s} {med:.3f} ms median ({best:.3f} best); centres within {np.abs(mu - mu_ref).max():.1e}, "
                f"distances within {np.abs(dist - dist_ref).max():.1e} of NumPy's"
            )


if __name__ == "__main__":
    main()
