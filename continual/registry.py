"""``--method`` names -> continual-learning methods: the one table every other list of methods derives from.

Each method declares itself in its own module (:class:`continual.base.MethodSpec`
on its class); this table lists the classes. The study's Table I runs and
capacity sweep (:mod:`study.plan`), the report's labels and row order
(:mod:`reporting.paper`) and its memory figure (:mod:`reporting.collect`)
read it, so adding a method is its module plus one line below.

Method modules import torch where they use it, so reading this table costs
no torch import (the report and study planning read it).
"""

from __future__ import annotations

from continual.base import ContinualConfig, ContinualMethod, MethodSpec
from continual.ewc import EWC
from continual.hyperdcm import HyperDCMEuc, HyperDCMHyp, HyperDCMVisFeat
from continual.joint import Joint
from continual.lwf import LwF
from continual.none import NoReplay
from continual.reservoir import TinyER
from continual.si import SynapticIntelligence
from pipeline.errors import ConfigError

#: Table I's methods with the upper bound (joint) last; table_i_methods() gives the paper's row order
METHODS: dict[str, type[ContinualMethod]] = {
    cls.spec.id: cls
    for cls in (NoReplay, EWC, SynapticIntelligence, LwF, TinyER, HyperDCMVisFeat, HyperDCMEuc, HyperDCMHyp, Joint)
}


def method_names() -> list[str]:
    return list(METHODS)


def method_spec(name: str) -> MethodSpec | None:
    cls = METHODS.get(name)
    return cls.spec if cls is not None else None


def table_i_methods() -> tuple[str, ...]:
    """The rows of the paper's Table I, in its order: upper bounds first, then the registry's order."""
    specs = [cls.spec for cls in METHODS.values()]
    return tuple(s.id for s in specs if s.reference) + tuple(s.id for s in specs if not s.reference)


def replay_methods() -> tuple[str, ...]:
    """Methods with a replay memory, in Table I order."""
    return tuple(m for m in table_i_methods() if METHODS[m].spec.replays)


def make_method(name: str, config: ContinualConfig, seed: int) -> ContinualMethod:
    if name not in METHODS:
        raise ConfigError(f"unknown method {name!r}; choose one of: {', '.join(METHODS)}")
    return METHODS[name](config, seed)
