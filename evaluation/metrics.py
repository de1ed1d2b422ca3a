"""Online navigation metrics: SR, SPL (Anderson et al. 2018), collisions per metre.

For N episodes with success S_i in {0, 1}, shortest-path length l_i from
start to goal and the length p_i of the path the robot actually drove::

    SR  = (1/N) sum_i S_i
    SPL = (1/N) sum_i S_i * l_i / max(p_i, l_i)
    collisions per metre = (sum_i c_i) / (sum_i p_i)

with c_i the collision events of episode i (a blocked motion, at most one
per control step; see :mod:`evaluation.online`). Collisions per metre is a
ratio of totals, so long episodes weigh more, as "collisions per metre
driven" over a whole evaluation means. When nothing was driven at all it is
0 if there were no collisions and ``None`` (undefined) otherwise.
SR and SPL are reported as percentages in the aggregate tables, as the
paper's Table II does.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np


def episode_spl(success: bool, shortest_m: float, path_m: float) -> float:
    """S * l / max(p, l) for one episode; l must be > 0 (Anderson et al. exclude l = 0)."""
    if not shortest_m > 0:
        raise ValueError(f"shortest path length must be > 0, got {shortest_m}")
    if not (math.isfinite(path_m) and path_m >= 0):
        raise ValueError(f"driven path length must be finite and >= 0, got {path_m}")
    return float(shortest_m / max(path_m, shortest_m)) if success else 0.0


def success_rate(successes: Sequence[bool] | np.ndarray) -> float:
    """Mean success in [0, 1]."""
    s = np.asarray(successes, dtype=np.float64)
    if s.size == 0:
        raise ValueError("no episodes")
    return float(s.mean())


def spl(successes: Sequence[bool] | np.ndarray, shortest_m: Sequence[float] | np.ndarray, path_m: Sequence[float] | np.ndarray) -> float:
    """SPL in [0, 1] over episodes."""
    s = np.asarray(successes, dtype=bool)
    l = np.asarray(shortest_m, dtype=np.float64)
    p = np.asarray(path_m, dtype=np.float64)
    if not (s.shape == l.shape == p.shape) or s.size == 0:
        raise ValueError(f"spl needs equal, non-empty shapes; got {s.shape}, {l.shape}, {p.shape}")
    return float(np.mean([episode_spl(bool(a), float(b), float(c)) for a, b, c in zip(s, l, p)]))


def collisions_per_metre(collisions: Sequence[int] | np.ndarray, path_m: Sequence[float] | np.ndarray) -> float | None:
    """Total collisions / total metres driven (0 with no driving and no collisions, None if undefined)."""
    lengths = np.asarray(path_m, dtype=np.float64)
    # a NaN total fails `p > 0` and would read as "nothing driven": 0.0, a perfect score that measured nothing
    if not bool(np.all(np.isfinite(lengths) & (lengths >= 0))):
        raise ValueError(f"driven path length must be finite and >= 0 in every episode, got {lengths[~(np.isfinite(lengths) & (lengths >= 0))][:3].tolist()}")
    c = float(np.sum(np.asarray(collisions, dtype=np.float64)))
    p = float(np.sum(lengths))
    if p > 0:
        return c / p
    return 0.0 if c == 0 else None


def episodes_line(rows: Sequence[Mapping[str, Any]]) -> str:
    """One evaluation's episodes in a line, as the diagnostic scripts print them: SR, collisions, metres driven."""
    # no episodes has no success rate: "n/a", where a nan would pass for a measured number in a log
    sr = f"{100.0 * success_rate([bool(r['success']) for r in rows]):5.1f}" if rows else "  n/a"
    return (
        f"SR {sr} % ({len(rows)} episodes)  collisions {sum(int(r['collisions']) for r in rows):4d}  "
        f"driven {sum(float(r['path_length']) for r in rows):6.1f} m"
    )


def aggregate(rows: Iterable[Mapping[str, Any]], by: Sequence[str] = ("method",)) -> list[dict[str, Any]]:
    """Table II rows: one per distinct value of ``by`` (in first-seen order).

    Each row has the ``by`` keys plus ``episodes``, ``sr`` (%), ``spl`` (%),
    ``collisions_per_m``, ``collisions``, ``path_length`` (m, total) and
    ``mean_steps``. Input rows need ``success``, ``shortest_path``,
    ``path_length``, ``collisions`` and ``steps``.
    """
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in by), []).append(r)
    out = []
    for key, rs in groups.items():
        s = [bool(r["success"]) for r in rs]
        l = [float(r["shortest_path"]) for r in rs]
        p = [float(r["path_length"]) for r in rs]
        c = [int(r["collisions"]) for r in rs]
        row: dict[str, Any] = dict(zip(by, key))
        cpm = collisions_per_metre(c, p)
        row.update(
            episodes=len(rs),
            sr=100.0 * success_rate(s),
            spl=100.0 * spl(s, l, p),
            collisions_per_m=cpm,
            collisions=int(sum(c)),
            path_length=float(sum(p)),
            mean_steps=float(np.mean([int(r["steps"]) for r in rs])),
        )
        out.append(row)
    return out
