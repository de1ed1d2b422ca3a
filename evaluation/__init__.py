"""Closed-loop (online) evaluation in the built-in simulator: the paper's Table II analog.

* :mod:`evaluation.policy_api`: the protocol a policy implements (waypoints in
  metres, robot frame) and scripted reference policies (oracle, still, straight);
* :mod:`evaluation.episodes`: seeded start/goal episodes per scene, with goal
  images and shortest-path lengths, drawn apart from the training legs;
* :mod:`evaluation.online`: the engine (controller, collisions, termination)
  and its results table;
* :mod:`evaluation.metrics`: SR, SPL (Anderson et al. 2018), collisions per metre;
* :mod:`evaluation.learned_policy`: a training run's EMA policy as an online
  policy (same image preprocessing as training, odometry-frame rotation),
  and ``evaluate_run_online`` storing results in ``<run>/online/``.

Only numpy and the simulator are needed, except by ``learned_policy``, which
imports torch when a run is loaded.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "OnlinePolicy": "evaluation.policy_api",
    "OraclePolicy": "evaluation.policy_api",
    "StandStillPolicy": "evaluation.policy_api",
    "StraightAheadPolicy": "evaluation.policy_api",
    "SpacingUnitsPolicy": "evaluation.policy_api",
    "evaluate_run_online": "evaluation.learned_policy",
    "load_run_policy": "evaluation.learned_policy",
    "Episode": "evaluation.episodes",
    "EpisodeConfig": "evaluation.episodes",
    "EpisodeSet": "evaluation.episodes",
    "make_episodes": "evaluation.episodes",
    "OnlineConfig": "evaluation.online",
    "OnlineResults": "evaluation.online",
    "evaluate_online": "evaluation.online",
    "run_episode_set": "evaluation.online",
    "run_scenes": "evaluation.online",
    "spl": "evaluation.metrics",
    "success_rate": "evaluation.metrics",
    "collisions_per_metre": "evaluation.metrics",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'evaluation' has no attribute {name!r}")
    return getattr(import_module(mod), name)
