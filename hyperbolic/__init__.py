"""Hyperbolic maths of HyperDCM: the Poincare ball, its distance and Karcher mean.

Used by the ``project`` and ``visfeat`` stages and by the cluster memory.
Importing this package imports torch and geoopt.
"""

from hyperbolic.ball import PoincareBall, float32_safe_norm

__all__ = ["PoincareBall", "float32_safe_norm"]
