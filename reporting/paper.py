"""The paper's method names, row order and published numbers, for orientation beside ours.

Everything here is copied from the HyperDCM paper's LaTeX source: Table I
(``tab:performance_comparison``, offline SR on real SACSoN + RECON data) and
Table II (``tab:habitat_metrics``, online evaluation in Habitat on
MatterPort3D scenes). The report prints them next to our numbers, always
labelled as the paper's: they come from other data, other robots and another
simulator, so they show the expected shape of the results, not targets our
numbers should match.
"""

from __future__ import annotations

from dataclasses import dataclass

from continual.registry import method_spec, table_i_methods


@dataclass(frozen=True)
class PaperMethod:
    """One method as the report names it: its :class:`continual.base.MethodSpec` seen from the tables."""

    method: str  #: our method id (``hyperdcm-pipe train --method``)
    label: str  #: the paper's row label, verbatim
    short: str  #: a short name for running text
    reference: bool = False  #: an upper bound, not a continual-learning method: never ranked "best"

#: Where the numbers below come from, for the report's captions.
TABLE_I_SOURCE = "HyperDCM paper, Table I (tab:performance_comparison): offline SR % on real SACSoN + RECON data"
TABLE_II_SOURCE = "HyperDCM paper, Table II (tab:habitat_metrics): online evaluation in Habitat, MatterPort3D scenes"

#: Table I: SR % at 1~A .. 1~E and Drop, per method id (the paper's five scenes A..E).
PAPER_TABLE_I: dict[str, tuple[float, float, float, float, float, float]] = {
    "joint": (66.5, 62.7, 58.1, 60.5, 60.2, 6.3),
    "none": (70.0, 40.6, 34.4, 25.2, 26.7, 43.3),
    "ewc": (67.4, 42.3, 35.7, 30.2, 27.3, 40.1),
    "si": (66.2, 44.7, 36.3, 29.4, 27.6, 38.6),
    "lwf": (66.5, 46.1, 38.5, 33.9, 29.1, 37.4),
    "tiny-er": (65.5, 45.5, 37.6, 31.5, 28.6, 36.9),
    "visfeat": (65.7, 48.6, 40.7, 37.5, 30.5, 35.2),
    "euc": (66.7, 48.2, 41.1, 36.0, 31.9, 34.8),
    "hyp": (70.0, 50.8, 55.2, 45.2, 41.5, 28.5),
}
PAPER_TABLE_I_COLUMNS: tuple[str, ...] = ("1~A", "1~B", "1~C", "1~D", "1~E", "Drop")

#: Table II: SR %, SPL %, collisions per metre (the paper has no EWC, SI or LwF rows here).
PAPER_TABLE_II: dict[str, tuple[float, float, float]] = {
    "joint": (63.1, 52.7, 0.13),
    "none": (39.2, 38.5, 0.37),
    "tiny-er": (41.7, 40.2, 0.29),
    "visfeat": (45.0, 42.0, 0.24),
    "euc": (49.8, 46.0, 0.22),
    "hyp": (56.0, 48.3, 0.17),
}


def paper_method(method: str) -> PaperMethod:
    """The naming its method spec declares; a method the registry lacks is named by its id and sorted last."""
    spec = method_spec(method)
    if spec is None:
        return PaperMethod(method, method, method)
    return PaperMethod(spec.id, spec.label, spec.paper_name, spec.reference)


def method_rank(method: str) -> int:
    """Position in Table I's row order (methods the registry lacks after all of its)."""
    ids = table_i_methods()
    return ids.index(method) if method in ids else len(ids)


#: Table I's rows, in the paper's order; the report keeps this order.
PAPER_METHODS: tuple[PaperMethod, ...] = tuple(paper_method(m) for m in table_i_methods() if m in PAPER_TABLE_I)
