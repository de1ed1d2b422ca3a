"""The one projection rule shared by ``project`` and ``visfeat``.

    z_s  = scale * z                                  (a fixed scale, same for every scene)
    z_s <- z_s * (R/2) / |z_s|   if |z_s| > R/2, R = max_radius   (clipped, counted)
    ball = phi(z_s) = tanh(sqrt(c)|z_s|) z_s / (sqrt(c)(|z_s| + eps))

Why: phi sends |z_s| to |ball| = tanh(sqrt(c)|z_s|)/sqrt(c), whose
hyperbolic radius d_H(0, ball) is 2|z_s|. Raw 128-d embeddings are often
long enough that tanh rounds to 1 in float32 (geoopt then pins them at norm
(1 - 4e-3)/sqrt(c), radius ~6.2/sqrt(c), and all their distances become the
same). The scale sets where typical points lie (the stage reports the
percentiles of the radius, and which scale would put its 95th percentile at
``target_p95_radius``); the clip bounds the radius at ``max_radius`` (default
5/sqrt(c): |ball| <= tanh(2.5)/sqrt(c) = 0.9866/sqrt(c), so 1 - c|ball|^2 >=
0.027, far from float32 rounding). The scale is a config constant, never estimated
per recording, so every scene is mapped by the same function and the key
says which.

Computation is float64 (:class:`hyperbolic.PoincareBall`); ``ball`` is stored
float32 and ``ball_norm``/``radius`` are computed from the stored values.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import math

from pydantic import Field, model_validator

from pipeline.stage import StageConfig

if TYPE_CHECKING:
    import numpy as np


class ProjectionConfig(StageConfig):
    """The projection's settings: the ``project`` stage's config; ``visfeat``'s extends it."""

    # at most 1e6: beyond, the ball's radius 1/sqrt(c) shrinks towards float32's smallest numbers and geoopt's
    # 1e-15 norm clamp; at c = 1e300 every stored ball point was exactly 0, under a warning that asked for another scale
    curvature: float = Field(
        1.0, gt=0, le=1e6, description="c of the Poincare ball (curvature -c), the same for every scene; at most 1e6."
    )
    scale: float = Field(1.0, gt=0, description="z_s = scale * z before projection (a fixed constant; see the stage report).")
    max_radius: float | None = Field(
        None, gt=0,
        description="Largest hyperbolic radius d_H(0, ball) = 2|z_s|; longer z_s are shortened (counted). "
        "None = 5/sqrt(curvature), i.e. sqrt(c)|ball| <= tanh(2.5) = 0.9866.",
    )
    eps: float = Field(1e-6, ge=0, le=1e-2, description="The paper's epsilon in phi(z).")
    target_p95_radius: float = Field(3.0, gt=0, description="Only for the report: the scale that would put the p95 radius here.")

    @model_validator(mode="after")
    def _check(self) -> ProjectionConfig:
        limit = 2.0 * math.atanh(1.0 - 4e-3)  # radius where float32 saturates (for every c: radius * sqrt(c))
        if self.max_radius is not None and self.max_radius * math.sqrt(self.curvature) >= limit:
            raise ValueError(
                f"max_radius * sqrt(curvature) = {self.max_radius * math.sqrt(self.curvature):.3f} reaches the float32 "
                f"saturation radius {limit:.3f}; choose max_radius < {limit / math.sqrt(self.curvature):.3f}"
            )
        return self

    @property
    def radius_cap(self) -> float:
        """max_radius, or its default 5/sqrt(c)."""
        return self.max_radius if self.max_radius is not None else DEFAULT_SCALED_RADIUS / math.sqrt(self.curvature)


# sqrt(c) * radius cap by default: |ball| <= tanh(2.5)/sqrt(c), 1 - c|ball|^2 >= 0.027
DEFAULT_SCALED_RADIUS = 5.0


def project(z: np.ndarray, cfg: ProjectionConfig) -> dict[str, np.ndarray]:
    """Ball points of the rows of ``z`` (N, D) by the rule above.

    The project and visfeat stages both write what this returns: a change to the rows it gives
    needs both stages' versions bumped, or visfeat entries keep rows of the old rule under their keys.
    """
    import numpy as np

    from hyperbolic.ball import PoincareBall

    ball = PoincareBall(cfg.curvature, eps=cfg.eps)
    z64 = np.asarray(z, dtype=np.float64) * cfg.scale
    n = np.linalg.norm(z64, axis=1) if len(z64) else np.zeros(0)
    cap = cfg.radius_cap / 2.0
    clipped = n > cap
    if clipped.any():
        z64[clipped] *= (cap / n[clipped])[:, None]
    x = ball.project(z64).numpy().astype(np.float32) if len(z64) else np.zeros_like(z64, dtype=np.float32)
    x64 = x.astype(np.float64)
    norm = np.linalg.norm(x64, axis=1) if len(x64) else np.zeros(0)
    radius = ball.radius(x64).numpy() if len(x64) else np.zeros(0)
    return {"ball": x, "ball_norm": norm, "radius": radius, "clipped": clipped, "scaled_norm": np.minimum(n, cap)}


def projection_report(z: np.ndarray, out: dict[str, np.ndarray], empty: np.ndarray, cfg: ProjectionConfig) -> dict[str, object]:
    """What goes into ``ctx.report.info``: the norm distributions and a scale suggestion."""
    import numpy as np

    keep = ~empty
    zn = np.linalg.norm(np.asarray(z, dtype=np.float64)[keep], axis=1) if keep.any() else np.zeros(0)
    info: dict[str, object] = {
        "curvature": cfg.curvature,
        "scale": cfg.scale,
        "max_radius": cfg.radius_cap,
        "z_norm": percentiles(zn),
        "scaled_norm": percentiles(out["scaled_norm"][keep]),
        "ball_norm": percentiles(out["ball_norm"][keep]),
        "radius": percentiles(out["radius"][keep]),
        "clipped": int(out["clipped"].sum()),
        "ball_norm_histogram": _histogram(out["ball_norm"][keep], 1.0 / math.sqrt(cfg.curvature)),
    }
    if zn.size and np.percentile(zn, 95) > 0:
        # radius = 2 * scale * |z| (below the clip), so this scale puts the p95 radius on target
        # significant digits, not decimals: a scale for huge |z| rounds to 0.0 (no valid scale) at 6 decimals
        info["suggested_scale"] = float(f"{cfg.target_p95_radius / (2.0 * np.percentile(zn, 95)):.6g}")
    return info


def percentiles(values: np.ndarray) -> dict[str, float]:
    """min, p5, p50, p95, max of ``values`` (empty dict for no values)."""
    import numpy as np

    if values.size == 0:
        return {}
    q = np.percentile(values, [0, 5, 50, 95, 100])
    return {k: round(float(v), 6) for k, v in zip(("min", "p5", "p50", "p95", "max"), q)}


def _histogram(values: np.ndarray, top: float, bins: int = 10) -> dict[str, list]:
    import numpy as np

    counts, edges = np.histogram(values, bins=bins, range=(0.0, top))
    return {"edges": [round(float(e), 4) for e in edges], "counts": [int(c) for c in counts]}


def projection_warnings(info: dict[str, object], cfg: ProjectionConfig, n: int) -> list[str]:
    out = []
    clipped = int(info["clipped"])  # type: ignore[arg-type]
    if n and clipped / n > 0.05:
        out.append(
            f"{clipped} of {n} embeddings ({clipped / n:.0%}) reached max_radius {cfg.radius_cap:.3g} and were clipped; "
            f"lower the scale (suggested {info.get('suggested_scale')})"
        )
    p95 = (info.get("radius") or {}).get("p95")  # type: ignore[union-attr]
    if p95 is not None and p95 < 0.2:
        out.append(
            f"p95 hyperbolic radius is {p95:.3g}: points sit near the centre, where the ball is almost flat; "
            f"raise the scale (suggested {info.get('suggested_scale')})"
        )
    return out
