"""What the study runs: every Table I method x seeds on the five demo scenes, in three sizes, and a capacity sweep.

``demo`` is the full pipeline at the ``cpu`` preset's defaults (12 epochs
per scene, 96 test cases per scene, the full simulator scenes), one seed by
default. ``quick`` is a smoke look at the same pipeline: small scenes (5
short trajectories each), 2 epochs per scene, 24 test cases, 1 closed-loop
episode per scene. Its numbers only show that every part runs; they are not
a result. ``study`` (:func:`study_plan`, ``hyperdcm-pipe study``) is the
benchmark that is meant to decide: 5 paired seeds, 288 test cases per scene
(one scene's binomial std at most 100 * sqrt(0.25 / 288) = 2.95 points, at SR
50 %; 22 legs per scene so the test splits hold that many, 8 epochs per scene:
at 3 the first scene stayed untrained, so Drop measured learning, not forgetting),
optionally the capacity sweep (:data:`CAPACITY_SWEEP` items for
the four replay methods, 3 seeds, no closed loop), on hierarchical or flat
scenes, with or without the platforms' yaw offsets. Each combination writes
its own recordings and report, so switching between them is cached.

Seeds are paired: a run's randomness comes from its seed alone (model
initialisation, sample order, goal masks, DDPM noise, evaluation noise;
``training.trainer``), never from the method, so seed s gives every method
the same initial weights and the same stream of current-scene batches.
"""

from __future__ import annotations

import glob
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from continual.registry import replay_methods, table_i_methods
from pipeline.errors import ConfigError
from pipeline.template import DEMO_SCENES
from sim.config import SimConfig

#: epochs per scene the cpu preset trains when the plan does not say (training.launch.DEFAULT_EPOCHS)
_CPU_EPOCHS = 12


@dataclass(frozen=True)
class OnlineProtocol:
    """The study's closed-loop protocol (Table II analog): a goal reached through a chain of subgoal images.

    NoMaD deploys with a topological map: images of a recorded route, the
    policy conditioned on the next one. Its goals in training lie at most
    ``max_dist_cat`` = 20 frames (5 s) ahead, so one goal image several
    seconds away asks for more than it learned (with a single goal 3-5 s
    away and 0.5 m success, the demo's joint reached 30 % SR and every
    continual method 0-5 %). Here each episode's reference path is the
    route: start-goal legs of ``leg_min_s``-``leg_max_s`` at the platform's
    top speed, at least ``min_goal_distance_m`` apart; a subgoal image every
    ``subgoal_spacing_s`` of driving along it; the next subgoal once the
    robot is within ``subgoal_radius_m`` of the current one; success is
    arriving within ``success_radius_m`` of the goal within the step limit
    (3x the shortest path's time at top speed).

    Seed ``s`` of a study evaluates every method on episode set ``s`` with
    diffusion-noise seed ``s`` (:meth:`seeds`), so the methods of one seed
    are paired on the same episodes.
    """

    episodes_per_scene: int = 8
    leg_min_s: float = 6.0
    leg_max_s: float = 10.0
    min_goal_distance_m: float = 1.0
    subgoal_spacing_s: float = 2.0
    subgoal_radius_m: float = 0.5
    success_radius_m: float = 0.5

    def with_settings(self, settings: list[str] | tuple[str, ...]) -> OnlineProtocol:
        """This protocol with ``field=value`` strings applied (the benchmarks' ``--protocol``), e.g. ``success_radius_m=1.0``."""
        names = {f.name: f for f in fields(self)}
        changes: dict[str, Any] = {}
        for setting in settings:
            name, sep, value = setting.partition("=")
            name = name.strip()
            if not sep or name not in names:
                raise ConfigError(f"protocol setting {setting!r}: write FIELD=VALUE with FIELD one of {', '.join(names)}")
            kind = int if names[name].type in (int, "int") else float
            try:
                changes[name] = kind(value)
            except ValueError:
                raise ConfigError(f"protocol setting {setting!r}: {name} takes {'an integer' if kind is int else 'a number'}") from None
            if not math.isfinite(changes[name]):
                raise ConfigError(f"protocol setting {setting!r}: {name} takes a finite number")
        return replace(self, **changes)

    def episode_config(self) -> Any:
        from evaluation.episodes import EpisodeConfig

        return EpisodeConfig(
            episodes_per_scene=self.episodes_per_scene, leg_min_s=self.leg_min_s, leg_max_s=self.leg_max_s,
            min_goal_distance_m=self.min_goal_distance_m, subgoal_spacing_s=self.subgoal_spacing_s,
        )

    def engine_config(self, settings: Sequence[str] = ()) -> Any:
        """The closed-loop engine's config, with ``FIELD=VALUE`` strings (the benchmarks' ``--engine``) applied, e.g. ``target_waypoint=2``."""
        from evaluation.online import OnlineConfig
        from pipeline.config import parse_override
        from pipeline.overrides import replace_fields

        changes = {}
        for setting in settings:
            key, value = parse_override(setting)
            changes[".".join(key)] = value
        engine = OnlineConfig(success_radius_m=self.success_radius_m, subgoal_radius_m=self.subgoal_radius_m)
        return replace_fields(engine, "engine", changes)

    @staticmethod
    def seeds(seed: int) -> dict[str, int]:
        """``evaluate_run_online`` keywords of study seed ``seed``: its episode set and noise seed."""
        return {"episode_seed": int(seed), "policy_seed": int(seed)}


@dataclass(frozen=True)
class TrainJob:
    """One training run of the study (and its closed-loop evaluation)."""

    method: str
    seed: int
    scenes: tuple[str, ...]
    preset: str
    epochs_per_scene: int | None
    #: ``--set`` overrides of the run (policy./train./method. sections)
    sets: tuple[str, ...]
    online: OnlineProtocol

    @property
    def label(self) -> str:
        """``hyp/seed0``; method settings show, so that jobs of a grid stay apart: ``ewc[ewc_lambda=1e6]/seed0``."""
        tuned = ",".join(s[len("method.") :] for s in self.sets if s.startswith("method."))
        return f"{self.method}[{tuned}]/seed{self.seed}" if tuned else f"{self.method}/seed{self.seed}"

    def units(self) -> float:
        """Relative amount of training work, for the ETA: scene-epochs (joint retrains all seen scenes)."""
        epochs = self.epochs_per_scene or _CPU_EPOCHS
        n = len(self.scenes)
        return float(epochs * (n * (n + 1) / 2 if self.method == "joint" else n))

    def units_before(self, stage: int, epoch: int) -> float:
        """The units of the stages before ``stage`` (0-based) and of ``epoch`` epochs into it: what a resumed run had done."""
        epochs = self.epochs_per_scene or _CPU_EPOCHS

        def weight(s: int) -> int:  # scenes a stage trains on
            return s + 1 if self.method == "joint" else 1

        return float(sum(epochs * weight(s) for s in range(stage)) + epoch * weight(stage))


#: memory sizes (items) of the capacity sweep; the paper's 1280 is the largest
CAPACITY_SWEEP: tuple[int, ...] = (64, 160, 320, 640, 1280)
#: the replay capacity every method has unless a run sets method.memory_size (continual.base.ContinualConfig)
DEFAULT_MEMORY_SIZE = 1280
#: test cases per scene in the study: the fewest multiple of 32 whose binomial std at SR 50 % is <= 3 points
#: (256 gives 3.1; 288 gives 2.95)
STUDY_EVAL_CASES = 288
#: legs per scene in the study: the demo's 14 leave only 214-359 eligible test cases per scene
#: (demo scenes A..E: 216, 359, 214, 248, 253), 22 give about 22/14 of that
STUDY_TRAJECTORIES = 22
#: epochs per scene in the study: 8 x 22 legs, about the demo's training work (12 x 14). At 3 (tried to fit the
#: capacity sweep into 2 hours on 2 cores) scene A stayed untrained (SR(1~A) 2-6 %); at 8 it reaches 34.6-37.2 % and
#: then is forgotten, which is what the benchmark measures
STUDY_EPOCHS = 8


def memory_size_of(sets: tuple[str, ...]) -> int:
    """The ``method.memory_size`` a job's ``--set`` strings give it (the default when none does)."""
    for s in reversed(sets):
        if s.startswith("method.memory_size="):
            return int(s.split("=", 1)[1])
    return DEFAULT_MEMORY_SIZE


@dataclass(frozen=True)
class StudyPlan:
    name: str
    data_dir: Path
    sim: SimConfig
    sim_seed: int = 0
    #: the rows of the paper's Table I, in its order (upper bound first)
    methods: tuple[str, ...] = field(default_factory=table_i_methods)
    seeds: tuple[int, ...] = (0,)
    scenes: tuple[str, ...] = DEMO_SCENES
    preset: str = "cpu"
    epochs_per_scene: int | None = None
    train_sets: tuple[str, ...] = ()
    online: OnlineProtocol = OnlineProtocol()
    #: project-config overrides (``--set`` strings), e.g. pointing the scenes at this plan's recordings
    project_sets: tuple[str, ...] = field(default=())
    #: capacity sweep: memory sizes, methods and seeds (no sizes: no sweep); sweep runs skip the closed loop
    sweep_capacities: tuple[int, ...] = ()
    #: the methods whose memory size the sweep varies: those with a replay memory
    sweep_methods: tuple[str, ...] = field(default_factory=replay_methods)
    sweep_seeds: tuple[int, ...] = (0, 1, 2)

    def main_jobs(self) -> list[TrainJob]:
        """The Table I runs: every method x seed."""
        return [
            TrainJob(m, s, self.scenes, self.preset, self.epochs_per_scene, self.train_sets, self.online)
            for s in self.seeds
            for m in self.methods
        ]

    def sweep_jobs(self) -> list[TrainJob]:
        """The capacity sweep's runs that the main runs do not already are (same method, seed and memory size)."""
        main_capacity = memory_size_of(self.train_sets)
        no_online = replace(self.online, episodes_per_scene=0)
        jobs = []
        for cap in self.sweep_capacities:
            for s in self.sweep_seeds:
                for m in self.sweep_methods:
                    if cap == main_capacity and m in self.methods and s in self.seeds:
                        continue  # the Table I run is this point of the sweep
                    sets = (*self.train_sets, f"method.memory_size={cap}")
                    jobs.append(TrainJob(m, s, self.scenes, self.preset, self.epochs_per_scene, sets, no_online))
        return jobs

    def jobs(self) -> list[TrainJob]:
        """All runs, the most work first (joint), so the pool's last job is a short one."""
        return sorted([*self.main_jobs(), *self.sweep_jobs()], key=lambda j: -j.units())

    def with_seeds(self, n: int) -> StudyPlan:
        return replace(self, seeds=tuple(range(n)))


def recordings_sets(data_dir: Path, scenes: tuple[str, ...]) -> tuple[str, ...]:
    """``--set`` strings pointing each scene at the simulator's recordings under ``data_dir``.

    A plan trains on the recordings it simulated, whatever an existing project config names
    (``demo --data DIR`` beside a config that reads data/sim would otherwise train on the old data).
    The folder is made absolute from the working directory, where the simulator writes: a config reads
    relative paths from its own folder, so ``-c proj/hyperdcm.toml`` looked for them under proj/ (no file
    there, or older recordings). Its name is a literal in the pattern (``runs [2026]`` is no character
    class) and a TOML string (a quote in it would end it; a character beyond U+FFFF stays itself, since
    JSON's surrogate-pair escape is no TOML escape); recordings inside the config's folder keep
    their relative labels, so the store's entries are the same.
    """
    folder = glob.escape(Path(os.path.abspath(data_dir)).as_posix())
    return tuple(f"scenes.{s}.recordings=[{json.dumps(f'{folder}/{glob.escape(s)}/*.mcap', ensure_ascii=False)}]" for s in scenes)


def demo_plan(data_dir: Path = Path("data/sim")) -> StudyPlan:
    return StudyPlan(name="demo", data_dir=data_dir, sim=SimConfig(), project_sets=recordings_sets(data_dir, DEMO_SCENES))


def quick_plan(data_dir: Path = Path("data/sim-quick")) -> StudyPlan:
    scenes = DEMO_SCENES
    return StudyPlan(
        name="quick",
        data_dir=data_dir,
        sim=SimConfig(recordings_per_scene=1, trajectories_per_scene=5, leg_min_s=8.0, leg_max_s=12.0),
        epochs_per_scene=2,
        train_sets=("train.eval_cases=24", "train.checkpoint_every_epochs=0"),
        # short routes (two or three subgoals): a smoke look at the chain, in half the closed-loop steps
        online=OnlineProtocol(episodes_per_scene=1, leg_min_s=3.0, leg_max_s=5.0),
        project_sets=recordings_sets(data_dir, scenes),
    )


def study_plan(
    seeds: int = 5,
    sweep: bool = False,
    structure: str = "hierarchical",
    yaw_offsets: bool = True,
    data_root: Path = Path("data"),
    quick: bool = False,
    closed_loop: bool = True,
    sweep_methods: tuple[str, ...] | None = None,
) -> StudyPlan:
    """The benchmark of ``hyperdcm-pipe study`` (see the module docstring); ``quick``: the quick plan's sizes.

    ``sweep_methods``: the replay methods the capacity sweep trains (default: all of them). The flat
    control renders the same images as the hierarchical worlds, so only the methods that read the
    scene graphs (``euc``, ``hyp``) can differ there; sweeping those alone halves its compute.

    The closed loop runs with the yaw offsets on or off alike: it deploys each
    run in the world and with the odometry offset its recordings' metadata
    state (evaluation.learned_policy.scene_setup, world_settings).
    """
    replaying = replay_methods()
    unknown = sorted(set(sweep_methods or ()) - set(replaying))
    if unknown or sweep_methods == ():
        raise ConfigError(f"sweep methods {', '.join(unknown) or '(none)'}: choose among the replay methods {', '.join(replaying)}")
    tag = f"{structure}-yaw-{'on' if yaw_offsets else 'off'}"
    base = quick_plan() if quick else demo_plan()
    name = f"study{'-quick' if quick else ''}-{tag}"
    data_dir = data_root / name
    sim = replace(base.sim, scene_structure=structure, yaw_offsets=yaw_offsets)
    if not quick:
        sim = replace(sim, trajectories_per_scene=STUDY_TRAJECTORIES)
    train_sets = base.train_sets if quick else (*base.train_sets, f"train.eval_cases={STUDY_EVAL_CASES}")
    online = base.online if closed_loop else replace(base.online, episodes_per_scene=0)
    return StudyPlan(
        name=name,
        data_dir=data_dir,
        sim=sim,
        seeds=tuple(range(seeds)),
        epochs_per_scene=base.epochs_per_scene if quick else STUDY_EPOCHS,
        train_sets=train_sets,
        online=online,
        project_sets=recordings_sets(data_dir, base.scenes),
        sweep_capacities=CAPACITY_SWEEP if sweep else (),
        sweep_methods=tuple(m for m in replaying if m in sweep_methods) if sweep_methods else replaying,
        sweep_seeds=tuple(range(min(3, seeds))) if not quick else (0,),
    )
