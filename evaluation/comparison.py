"""A closed-loop comparison: training runs and scripted policies driving the same episodes in the same worlds.

What makes the methods of one comparison comparable:

* the scenes: given, or the union of the runs' training scenes (in the
  simulator's order), so a run is also evaluated on scenes it was not
  trained on (marked unseen in its results);
* the episodes: the first run's episode settings (its recordings' simulator
  seed, the route template) are handed to every other run, and each scene's
  episode set is drawn once and driven by every method (a run whose
  recordings came from another simulator seed is warned about: it drives
  worlds it was not trained in);
* the labels: two runs of one method, or a run named like a scripted
  policy, are labelled by their run ids.

Each run's results are stored in its run directory and reused when its
settings match (:mod:`evaluation.learned_policy`). Planning builds no model
and draws no episode, so a bad run fails before any work.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from evaluation.episodes import EpisodeConfig, EpisodeSet, make_episodes
from evaluation.online import OnlineConfig, OnlineResults, evaluate_online
from evaluation.policy_api import scripted_policy

if TYPE_CHECKING:
    from evaluation.learned_policy import RunEvaluation

Say = Callable[[str], None]

#: the scenes of a comparison of scripted policies only, unless given
ALL_SCENES = "A,B,C,D,E"


@dataclass
class ComparisonPlan:
    """Who drives which episodes; :attr:`episode_sets` are drawn on first use."""

    scenes: list[str]
    episode_configs: dict[str, EpisodeConfig]
    scripted: list[str]
    runs: list[RunEvaluation]
    config: OnlineConfig
    _sets: dict[str, EpisodeSet] = field(default_factory=dict)

    def episode_sets(self) -> dict[str, EpisodeSet]:
        """Each scene's episodes, drawn once and shared by every method."""
        for s in self.scenes:
            if s not in self._sets:
                self._sets[s] = make_episodes(s, self.episode_configs[s])
        return self._sets


@dataclass
class ComparisonResults:
    results: OnlineResults
    #: episodes read back from the runs' stored results instead of driven now
    reused: int


def comparison_scenes(run_dirs: Sequence[Path], scenes: str | None) -> list[str]:
    """``scenes`` as simulator ids, or by default the union of the runs' training scenes (all scenes without runs)."""
    from sim.generate import parse_scene_ids

    if scenes is not None or not run_dirs:
        return parse_scene_ids(ALL_SCENES if scenes is None else scenes)  # an empty --scenes is an error, not every scene
    from evaluation.learned_policy import open_run
    from sim.themes import SCENE_IDS

    trained = {s for d in run_dirs for s in open_run(d)[1].scenes}
    return [s for s in SCENE_IDS if s in trained] or parse_scene_ids(ALL_SCENES)


def plan_comparison(
    run_dirs: Sequence[Path],
    scripted: Sequence[str],
    scenes: list[str],
    episodes_per_scene: int,
    config: OnlineConfig,
    template: EpisodeConfig,
    *,
    stage: int | None = None,
    seed: int | None = None,
    episode_seed: int = 0,
    policy_seed: int = 0,
    device: str = "cpu",
) -> ComparisonPlan:
    """Plan every run's evaluation on ``scenes`` with the first run's episode settings.

    ``seed`` is the simulator seed of the worlds (None: the first run's
    recordings' seed; 0 without runs); ``template`` gives the routes' other
    settings.
    """
    plans: list[RunEvaluation] = []
    if run_dirs:
        from evaluation.learned_policy import plan_run_evaluation

        shared: dict[str, EpisodeConfig] | None = None
        for d in run_dirs:
            plan = plan_run_evaluation(
                d, scenes, episodes_per_scene, config, stage=stage, seed=seed, episode_seed=episode_seed,
                policy_seed=policy_seed, episode_configs=shared, episode_config=template, device=device,
            )
            shared = shared or plan.episode_configs  # the first run's worlds for everyone
            plans.append(plan)
        ecfgs = dict(shared or {})
    else:
        ecfgs = {s: replace(template, episodes_per_scene=episodes_per_scene, seed=seed or 0, episode_seed=episode_seed) for s in scenes}
    return ComparisonPlan(scenes, ecfgs, list(scripted), plans, config)


def run_comparison(
    plan: ComparisonPlan, *, force: bool = False, threads: int = 1, say: Say = lambda m: None, warn: Say | None = None,
) -> ComparisonResults:
    """Drive the scripted policies, then each run (reusing its stored results unless ``force``); ``say`` narrates.

    ``warn`` (default: ``say``) gets what a reader of the table must know: a run driven in a
    world assumed because its recordings could not be read back.
    """
    warn = warn or say
    results = OnlineResults()
    for name in plan.scripted:
        results.extend(evaluate_online(lambda scene, n=name: scripted_policy(n), plan.scenes, method=name, config=plan.config, episode_sets=plan.episode_sets()))
    methods = [r.spec.method for r in plan.runs]
    reused = 0
    for run in plan.runs:
        for line in run.warnings():
            warn(f"warning: {line}")
        res = None if force else run.cached()
        if res is not None:
            say(f"{run.spec.run_id}: reusing {run.out_dir} (same settings; --force recomputes)")
            reused += len(res.rows)
        else:
            res = _evaluate_run(run, plan, threads, say)
        clash = methods.count(run.spec.method) > 1 or run.spec.method in plan.scripted
        results.extend(_relabel(res, run.spec.run_id) if clash else res)
    return ComparisonResults(results, reused)


def _evaluate_run(run: RunEvaluation, plan: ComparisonPlan, threads: int, say: Say) -> OnlineResults:
    import torch

    torch.set_num_threads(max(1, threads))
    ck = run.settings["checkpoint"]
    say(f"{run.spec.run_id}: {ck['file']} (after stage {ck['stage']}, {ck['stage_scene']}) on {','.join(run.scenes)}")
    if run.unseen_scenes:
        say(f"{run.spec.run_id}: not trained on {','.join(run.unseen_scenes)} (marked unseen in the results)")

    def show(scene: str, r: OnlineResults) -> None:
        say(f"  {run.spec.run_id} {scene}: {len(r.rows)} episodes, {r.env_steps} steps in {r.seconds:.1f} s")

    res = run.run_episodes(plan.episode_sets(), show)
    say(f"{run.spec.run_id}: wrote {run.out_dir}")
    return res


def _relabel(results: OnlineResults, label: str) -> OnlineResults:
    """A copy of ``results`` whose rows carry ``label`` as the method (two runs of one method in one table)."""
    out = OnlineResults(config=results.config, episodes=list(results.episodes), seconds=results.seconds, env_steps=results.env_steps)
    out.rows = [{**r, "method": label} for r in results.rows]
    return out
