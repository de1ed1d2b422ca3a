"""Continual-learning methods for the sequential trainer.

:mod:`continual.base` defines the hook protocol and the shared settings,
:mod:`continual.hooks` what the trainer hands the hooks;
:mod:`continual.registry` maps ``--method`` names to classes. The paper's
contribution is :class:`continual.cluster_memory.ClusterMemory`, used by the
HyperDCM variants in :mod:`continual.hyperdcm`.
"""
