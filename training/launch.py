"""From command-line arguments to a ready :class:`training.trainer.SequentialTrainer`.

Resolves the preset and ``--set`` overrides into the three configs, checks
that every artifact the method reads is committed (and stops with the
``hyperdcm-pipe run extract --scene X`` command if not), computes the run id
from all of it and opens the run directory inside the store.

Overrides are ``section.field=value`` with section ``policy``
(:class:`policies.nomad.config.NomadConfig`), ``train``
(:class:`training.config.TrainConfig`) or ``method``
(:class:`continual.base.ContinualConfig`); values are TOML literals
(``--set policy.lr=3e-4 --set train.waypoint_spacing={A=0.125}``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from continual.base import ContinualConfig, ContinualMethod
from continual.registry import make_method
from pipeline.config import parse_override
from pipeline.errors import ConfigError, HyperdcmError
from pipeline.runner import Runner
from policies.nomad.config import NomadConfig, preset as make_preset
from training.config import TrainConfig
from training.data import SceneInputs, resolve_inputs
from training.distributed import Dist
from training.run_dir import RunDir, RunSpec, run_dir_for
from training.trainer import EpochDone, Log, SequentialTrainer

#: epochs per scene when --epochs-per-scene is not given: the paper's 20 for
#: 'paper'; for 'cpu', what fits the 2-core demo budget (see training.config docs)
DEFAULT_EPOCHS = {"paper": 20, "cpu": 12}
SECTIONS = ("policy", "train", "method")


@dataclass
class PreparedRun:
    spec: RunSpec
    run_dir: RunDir
    trainer: SequentialTrainer
    inputs: dict[str, SceneInputs]


@dataclass
class RunPlan:
    """A run resolved from its arguments, before anything is built: configs, inputs, id, directory."""

    spec: RunSpec
    run_dir: RunDir
    inputs: dict[str, SceneInputs]
    policy: NomadConfig
    train: TrainConfig
    method_config: ContinualConfig
    method: ContinualMethod


def split_overrides(overrides: Sequence[str]) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """(training overrides by section, the rest -- project-config overrides for the Session, ``train.logging.*`` too)."""
    out: dict[str, dict[str, Any]] = {s: {} for s in SECTIONS}
    rest = []
    for text in overrides:
        parts, value = parse_override(text)
        if parts[:2] == ["train", "logging"]:  # [train.logging] is project config, not part of the run
            rest.append(text)
        elif parts[0] in SECTIONS:
            if len(parts) != 2:
                raise ConfigError(f"--set {text!r}: write {parts[0]}.FIELD=VALUE")
            out[parts[0]][parts[1]] = value
        else:
            rest.append(text)
    return out, rest


def run_scene_order(scenes: Sequence[str] | None, runner: Runner) -> list[str]:
    """The scenes a run trains on, in order: ``scenes``, or every scene the project declares; each at most once."""
    names = runner.config.scene_ids(scenes)
    if len(set(names)) != len(names):
        raise ConfigError(f"--scenes lists a scene twice: {','.join(names)}")
    if not names:
        raise ConfigError("no scenes: declare [scenes.X] in hyperdcm.toml or pass --scenes")
    return names


def check_replay_share(method: str, cl: ContinualMethod, method_cfg: ContinualConfig, policy: NomadConfig) -> None:
    """A replay method asked to replay (ratio > 0) replays at least one sample per step.

    Why: the trainer appends round(replay_ratio * batch_size) samples, which is 0 for a batch of 1
    at the default 0.5; the run would then train exactly as `none` under the replay method's name.
    """
    if not cl.uses_replay or method_cfg.replay_ratio <= 0:
        return
    if round(method_cfg.replay_ratio * policy.batch_size) == 0:
        raise ConfigError(
            f"method.replay_ratio={method_cfg.replay_ratio:g} x policy.batch_size={policy.batch_size} rounds to 0 replayed "
            f"samples per step, so {method} would train exactly as `none`; raise method.replay_ratio above "
            f"{0.5 / policy.batch_size:.3g} (Python rounds half to even) or policy.batch_size, or set method.replay_ratio=0 "
            "for no replay on purpose"
        )


def check_spacing_scenes(train: TrainConfig, runner: Runner) -> None:
    """Every scene ``train.waypoint_spacing`` names is declared in the project.

    Why: a spacing for a scene that does not exist (a typo, ``{a = 0.1}`` for A) would be silently
    unused -- the scene falls back to its median step -- while still naming a new run.
    Undeclared scenes only, not scenes outside this run's order: closed-loop evaluation uses the
    spacing of a scene the run never trained on.
    """
    declared = runner.config.scene_ids()
    unknown = sorted(set(train.waypoint_spacing) - set(declared))
    if unknown:
        raise ConfigError(
            f"train.waypoint_spacing names scene(s) {', '.join(unknown)} that {runner.config.where} does not declare "
            f"(declared: {', '.join(declared) or 'none'}); use the scene ids of [scenes.X]"
        )


def plan_run(
    runner: Runner,
    method: str,
    scenes: Sequence[str] | None = None,
    preset: str = "cpu",
    epochs_per_scene: int | None = None,
    seed: int = 0,
    overrides: dict[str, dict[str, Any]] | None = None,
) -> RunPlan:
    """Resolve configs and inputs (a missing artifact is an error here) and name the run; writes nothing."""
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed} (it seeds NumPy's SeedSequence and torch, which take non-negative integers)")
    if seed >= 2**63:  # the results tables store it as int64: a larger one failed after the first stage had trained
        raise ConfigError(f"--seed must be below 2**63 = {2**63}, got {seed}")
    overrides = overrides or {s: {} for s in SECTIONS}
    policy: NomadConfig = make_preset(preset, **overrides.get("policy", {}))
    train_over = dict(overrides.get("train", {}))
    if epochs_per_scene is not None:
        given = train_over.get("epochs_per_scene", epochs_per_scene)
        if given != epochs_per_scene:  # one of the two would be silently ignored
            raise ConfigError(
                f"--epochs-per-scene {epochs_per_scene} and --set train.epochs_per_scene={given} disagree; give only one of them"
            )
        train_over["epochs_per_scene"] = epochs_per_scene
    train_over.setdefault("epochs_per_scene", DEFAULT_EPOCHS[preset])
    train = TrainConfig().replace(**train_over)
    method_cfg = ContinualConfig().replace(**overrides.get("method", {}))
    cl = make_method(method, method_cfg, seed)
    check_replay_share(method, cl, method_cfg, policy)
    names = run_scene_order(scenes, runner)
    check_spacing_scenes(train, runner)
    inputs = resolve_inputs(runner, names, cl.embedding[0] if cl.embedding else None)
    spec = RunSpec(
        method=method,
        scenes=tuple(names),
        preset=preset,
        seed=seed,
        policy=policy.to_dict(),
        train=train.to_dict(),
        method_config=method_cfg.for_method(cl.config_fields),
        inputs={s: inputs[s].keys for s in names},
    )
    return RunPlan(spec, run_dir_for(runner.store, spec), inputs, policy, train, method_cfg, cl)


def prepare(
    runner: Runner,
    method: str,
    scenes: Sequence[str] | None = None,
    preset: str = "cpu",
    epochs_per_scene: int | None = None,
    seed: int = 0,
    overrides: dict[str, dict[str, Any]] | None = None,
    device: str = "cpu",
    log: Log | None = None,
    on_epoch: Callable[[EpochDone], None] | None = None,
    dist: Dist | None = None,
    initialise: bool = True,
    plan: RunPlan | None = None,
) -> PreparedRun:
    """:func:`plan_run` (or the ``plan`` the caller already made), then create the run directory (unless ``initialise`` is False) and the trainer.

    ``dist``: this process's rank in a data-parallel run (:mod:`training.distributed`);
    only one process (the launcher, or rank 0) should initialise the directory.
    """
    # A lease keeps a concurrent `cache gc` off the inputs between finding them and pinning them
    # (RunDir.initialise); entries are looked up again once the lease names them.
    with runner.store.lease([], holder=f"train {method} seed {seed}") as lease:
        plan = plan or plan_run(runner, method, scenes, preset, epochs_per_scene, seed, overrides)
        lease.add([k for s in plan.inputs.values() for k in s.keys])
        gone = [e.key[:12] for s in plan.inputs.values() for e in (*s.frames, *s.embeddings) if runner.store.get(e.stage, e.key) is None]
        if gone:
            raise HyperdcmError(f"input entries {', '.join(gone)} were removed while the run started (a concurrent `cache gc`?); rerun the command")
        if initialise:
            plan.run_dir.initialise(plan.spec, runner.store)
    trainer = SequentialTrainer(
        plan.spec, plan.run_dir, plan.inputs, plan.policy, plan.train, plan.method_config, plan.method,
        device=device, log=log, on_epoch=on_epoch, dist=dist,
    )
    return PreparedRun(plan.spec, plan.run_dir, trainer, plan.inputs)
