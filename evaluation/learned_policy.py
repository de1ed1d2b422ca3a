"""Learned policies of training runs, driven in closed loop: the Table II analog for trained methods.

A training run (:mod:`training.run_dir`) keeps a checkpoint after every
stage. This module turns one of them into an
:class:`~evaluation.policy_api.OnlinePolicy` and evaluates it with the
engine of :mod:`evaluation.online`, writing ``<run_dir>/online/``.

What the policy sees must be what training saw
------------------------------------------------
Training frames are the simulator's camera images JPEG-encoded by the
recorder (the recording's ``jpeg_quality``), then put through the ``decode``
stage (4:3 centre crop, resize to 160x120, JPEG at decode's quality; a
recorder JPEG that already has the output size is kept byte for byte), then
decoded and resized to the policy's ``image_size`` and ImageNet-normalised
by :class:`training.data.BatchAssembler`. :class:`FramePreprocessor` runs a
rendered view through the same functions -- decode's
:class:`~stages.decode.imaging.ImageProcessor` (once as the camera's
encoder, once as decode itself), :func:`training.data.decode_images` and
:meth:`training.data.BatchAssembler.normalise` -- with the decode settings
read from the manifests of the frames entries the run trained on and the
JPEG quality from the recordings' simulator metadata (defaults where those
are gone). Each distinct frame is preprocessed once per control step window
(the context shifts by one frame a step), by content digest.

What the policy says must be read as training meant it
------------------------------------------------------
:class:`NomadSampler` samples exactly as the trainer's offline evaluation
(:func:`training.evaluate.evaluate_cases`): EMA weights in eval mode,
``NomadPolicy.encode`` with the goal visible, ``NomadDiffusion.sample``
(``num_diffusion_iters`` DDPM steps, unnormalised with NoMaD's action stats
and cumsummed), so its output is in the units of ``batch.actions``: metres
divided by the scene's waypoint spacing, in the frame of the *recorded*
heading. :class:`~evaluation.policy_api.SpacingUnitsPolicy` then multiplies
by the spacing the trainer normalised that scene's actions with (the
``waypoint_spacing_m`` of its rows in results.parquet; for a scene the run
never trained on, ``train.waypoint_spacing[scene]`` when set, else the
platform's ``metric_waypoint_spacing``, speed / 4 Hz) and rotates by the
odometry yaw offset the labels carry: the recordings' ``odom_yaw_offset_deg``
(their simulator metadata; the platform's where unknown) plus decode's
``yaw_offset``.

Where the policy drives must be where the recordings were made: each
scene's episodes run in the world of the recordings' simulator seed, camera
size, camera mount (with or without the platform's yaw offset,
``SimConfig.yaw_offsets``) and scene structure, read from their metadata
(:func:`world_settings`; the defaults where unknown), and the engine renders
every view from that world.

One batch for all scenes: :meth:`RunEvaluation.run_episodes` drives every
scene's episodes in one lockstep batch with a :class:`MultiScenePolicy`,
which runs the vision encoder and each DDPM step of the noise network once
per control step over all running episodes (the small network's cost is
per call, hardly per row), while each scene keeps its own preprocessing,
spacing, odometry rotation and noise stream.

Noise and reproducibility: each scene's generator is seeded by
(``policy_seed``, scene), so a rerun draws the same noise, and it draws
only for that scene's running episodes (in slot order, initial noise and
each scheduler step's variance noise: :meth:`NomadDiffusion.sample_groups`),
so a scene's draws do not depend on the scenes evaluated with it. The noise
rows follow the engine's batch (episodes still running), so the number of
episodes and ``OnlineConfig.batch_size`` (a batch of that many slots may
span scenes) change the draws; both are part of the stored settings.

Results and reuse: :func:`evaluate_run_online` writes
``online_episodes.parquet`` and ``online_summary.json`` into
``<run_dir>/online/``, with every setting that changes the numbers (and the
key of those settings) under ``config.learned``, and keeps a copy under
``online/by_settings/<key>/``. A later call with the same settings reads
them back instead of driving the episodes again, also after other settings
were evaluated in between (the kept copy becomes the current one); a setting
never evaluated -- scenes, episodes, engine config, checkpoint, seeds --
computes.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from evaluation.episodes import EpisodeConfig, EpisodeSet, make_episodes
from evaluation.online import ENGINE_VERSION, OnlineConfig, OnlineResults, run_scenes
from evaluation.online_files import BY_SETTINGS_DIR, ONLINE_DIR
from evaluation.policy_api import SpacingUnitsPolicy, spacing_units_to_base
from pipeline.errors import ConfigError, HyperdcmError
from pipeline.filehash import sha256_file
from policies.nomad.config import NomadConfig

if TYPE_CHECKING:
    import torch

    from policies.nomad.diffusion import NomadDiffusion
    from policies.nomad.model import NomadPolicy
    from stages.decode.config import DecodeConfig
    from training.run_dir import RunDir, RunSpec

#: Bump when the same run and settings would now give different online numbers.
LEARNED_EVAL_VERSION = "1"

Progress = Callable[[str, OnlineResults], None]


class LearnedPolicyError(HyperdcmError):
    """A training run cannot be turned into a closed-loop policy; the message says what to do."""

    exit_code = 9


# ---------------------------------------------------------------------------------------------
# the run and its checkpoint


def open_run(run_dir: Path) -> tuple[RunDir, RunSpec]:
    """The run directory and its spec, or a LearnedPolicyError naming what is wrong with ``run_dir``."""
    from training.run_dir import RunDir

    path = Path(run_dir)
    if not path.exists():
        raise LearnedPolicyError(
            f"{path}: no such training run directory; give the directory `hyperdcm-pipe train` printed "
            "(<store>/runs/<method>-<hash>) or a run id"
        )
    run = RunDir(path)
    if not run.spec_path.exists():
        raise LearnedPolicyError(
            f"{path}: not a training run directory (no run.json); give a directory under <store>/runs/ that "
            "`hyperdcm-pipe train` (the training consumer) created, or a run id"
        )
    try:
        spec = run.spec()
    except (TypeError, ValueError, AttributeError) as exc:
        # valid JSON of the wrong shape (a list, a spec missing fields) gets past RunDir.spec's own checks
        raise LearnedPolicyError(
            f"{run.spec_path}: not a readable run spec ({type(exc).__name__}: {str(exc)[:200]}); the run directory is "
            "damaged: retrain with the same `hyperdcm-pipe train` command"
        ) from None
    except HyperdcmError as exc:
        raise LearnedPolicyError(f"{exc}; the run directory is damaged: retrain with the same `hyperdcm-pipe train` command") from None
    return run, spec


def train_command(spec: RunSpec) -> str:
    """The `hyperdcm-pipe train` command line that (re)creates or resumes a run (its --set options aside)."""
    return f"hyperdcm-pipe train --method {spec.method} --scenes {','.join(spec.scenes)} --preset {spec.preset} --seed {spec.seed}"


def select_checkpoint(run: RunDir, spec: RunSpec, stage: int | None = None) -> tuple[Path, int]:
    """(path, 1-based stage) of the stage checkpoint to evaluate: the final stage's unless ``stage`` is given.

    An unfinished run is an error rather than a silent evaluation of a
    partial model: the table would otherwise mix "1~E" and "1~C" policies.
    """
    n = len(spec.scenes)
    found = {}
    # training.checkpoint.stage_checkpoints' pattern; globbed here because importing that module
    # imports torch (a second of start-up), which a reuse of stored results never needs
    for p in sorted(run.checkpoints.glob("stage-*.pt")):
        try:
            found[int(p.name.split("-")[1])] = p
        except (IndexError, ValueError):
            continue
    resume = f"rerun `{train_command(spec)}` (with the same --set options) to resume it"
    if not found:
        raise LearnedPolicyError(
            f"{run.path}: the run has no stage checkpoint in {run.checkpoints} yet (no stage finished); {resume}"
        )
    want = n if stage is None else int(stage)
    if not 1 <= want <= n:
        raise LearnedPolicyError(f"{run.path}: --stage {want} is outside 1..{n} (the run trains {','.join(spec.scenes)})")
    if want not in found:
        done = ", ".join(str(k) for k in sorted(found))
        what = "the final stage" if stage is None else f"stage {want}"
        raise LearnedPolicyError(
            f"{run.path}: {what} ({spec.scenes[want - 1]}) has no checkpoint; finished stages: {done}. "
            f"{resume}, or pass --stage {max(found)}"
        )
    return found[want], want




def load_ema_policy(path: Path, spec: RunSpec, device: str = "cpu") -> tuple[NomadPolicy, NomadConfig]:
    """The checkpoint's EMA weights in a fresh :class:`NomadPolicy` (eval mode), as the trainer evaluates."""
    import torch

    from policies.nomad.ema import EmaWeights
    from policies.nomad.model import NomadPolicy
    from training.checkpoint import load_checkpoint
    from training.distributed import check_request

    # `--device gpu` or cuda on a CPU-only torch: training's one-line ConfigError, not torch's RuntimeError
    check_request(1, device)
    cfg = NomadConfig.from_dict(spec.policy)
    state = load_checkpoint(path)  # a torn or foreign file is a CheckpointError (exit 4)
    if state.get("run_id") != spec.run_id:
        raise LearnedPolicyError(f"{path} belongs to run {state.get('run_id')}, not {spec.run_id}; move it out of this run's checkpoints/")
    model = NomadPolicy(cfg)
    try:
        model.load_state_dict(state["model"])
        ema = EmaWeights(model, cfg.ema_power, cfg.ema_max_decay)
        ema.load_state_dict(state["ema"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise LearnedPolicyError(
            f"{path}: the weights do not fit the run's policy config ({type(exc).__name__}: {str(exc)[:200]}); "
            f"the checkpoint was written by another code version: delete it and rerun `{train_command(spec)}`"
        ) from None
    out = ema.averaged(model).to(torch.device(device))
    return out.eval(), cfg


# ---------------------------------------------------------------------------------------------
# how the run's frames were made (per scene)


@dataclass(frozen=True)
class SceneProvenance:
    """How a scene's training frames were produced, as far as the store and the recordings still say.

    ``source`` is ``"run inputs"`` when the decode settings come from the
    manifests of the frames entries the run read, ``"defaults"`` when none
    is readable (another store, collected entries, an unseen scene of a run
    whose other scenes are gone too).
    """

    decode: dict[str, Any]
    source: str
    #: simulator seed of the recordings (their MCAP metadata), None when unknown
    sim_seed: int | None = None
    #: JPEG quality of the recordings' camera images, None when unknown
    camera_jpeg_quality: int | None = None
    #: (width, height) of the recordings' camera images, None when unknown
    camera_size: tuple[int, int] | None = None
    #: odometry yaw offset (deg) the recordings were made with (their metadata), None when unknown
    odom_yaw_offset_deg: float | None = None
    #: camera yaw offset (deg) the recordings were made with, None when unknown
    camera_yaw_offset_deg: float | None = None
    #: the recordings' scene structure ("hierarchical" | "flat"), None when unknown
    scene_structure: str | None = None
    #: the recordings whose metadata gave the above
    recordings: tuple[str, ...] = ()

    def decode_config(self) -> DecodeConfig:
        from stages.decode.config import DecodeConfig

        known = set(DecodeConfig.model_fields)
        return DecodeConfig(**{k: v for k, v in self.decode.items() if k in known})


def _scene_decode_entries(run: RunDir, spec: RunSpec, scene: str) -> list[Any]:
    """The committed decode entries the run read for ``scene`` (empty when the store is not at hand)."""
    from pipeline.store import store_holding
    from training.run_dir import RUNS_DIR

    store = store_holding(run.path, RUNS_DIR)
    if store is None:
        return []
    out = []
    for key in spec.inputs.get(scene, []):
        try:
            entry = store.get("decode", key)
        except HyperdcmError:
            entry = None
        if entry is not None:
            out.append(entry)
    return out


def _world_facts(md: Mapping[str, str]) -> tuple[float | None, float | None, str | None] | None:
    """(odometry offset, camera offset, structure) of one recording's metadata, each None where older metadata lacks it."""

    def num(key: str) -> float | None:
        try:
            return float(md[key])
        except (KeyError, ValueError):
            return None

    out = (num("odom_yaw_offset_deg"), num("camera_yaw_offset_deg"), md.get("scene_structure") or None)
    return None if out == (None, None, None) else out


def scene_provenance(run: RunDir, spec: RunSpec, scene: str) -> SceneProvenance:
    """Decode settings and recording metadata of ``scene`` (another trained scene's decode settings if unseen).

    Seed, JPEG quality and image size come from the first of the scene's
    recordings whose simulator metadata is readable; the yaw offsets and the
    scene structure from all recordings that state them, which must agree
    (a ConfigError naming the files otherwise: one deployment cannot match
    recordings made two ways).
    """
    from sim.recorder import read_metadata

    entries = _scene_decode_entries(run, spec, scene)
    decode: dict[str, Any] | None = dict(entries[0].manifest.get("config", {})) if entries else None
    if decode is None:  # unseen scene: the project's decode config is shared by all scenes
        for other in spec.scenes:
            es = _scene_decode_entries(run, spec, other)
            if es:
                decode = dict(es[0].manifest.get("config", {}))
                break
    seed = quality = None
    size = None
    facts: dict[tuple[float | None, float | None, str | None], list[str]] = {}
    for e in entries:
        src = e.manifest.get("source", {}).get("path")
        md = read_metadata(Path(src)) if src and Path(src).exists() else None
        if md is None or md.get("scene") != scene:
            continue
        world = _world_facts(md)
        if world is not None:
            facts.setdefault(world, []).append(str(src))
        if seed is not None:
            continue
        try:
            seed, quality = int(md["seed"]), int(md["jpeg_quality"])
            size = (int(md["image_width"]), int(md["image_height"]))
        except (KeyError, ValueError):
            seed = quality = size = None
    if len(facts) > 1:
        ways = "; ".join(
            f"odometry yaw offset {_deg(o)}, camera yaw offset {_deg(c)}, structure {st or 'unknown'}: {', '.join(files)}"
            for (o, c, st), files in facts.items()
        )
        raise ConfigError(
            f"run {spec.run_id}: the recordings of scene {scene} were generated in different ways ({ways}); "
            "the closed loop can deploy in one of them only: train on recordings generated with one simulator config"
        )
    odom = camera = structure = None
    files: tuple[str, ...] = ()
    if facts:
        ((odom, camera, structure), found), = facts.items()
        files = tuple(found)
    return SceneProvenance(
        decode or {}, "run inputs" if decode is not None else "defaults", seed, quality, size, odom, camera, structure, files,
    )


def _deg(v: float | None) -> str:
    return "unknown" if v is None else f"{v:g} deg"


def world_settings(scene: str, provenance: SceneProvenance) -> dict[str, Any]:
    """``EpisodeConfig`` world settings (``yaw_offsets``, ``structure``) that rebuild the world ``provenance``'s recordings show.

    Unknown (real recordings, older simulator metadata): the defaults, the
    platform's camera mount and the hierarchical structure. A recorded camera
    offset of 0 where the platform's is not means recordings made without
    yaw offsets; any other offset that is not the platform's cannot be
    rebuilt and is a ConfigError.
    """
    from sim.themes import platform_of

    out: dict[str, Any] = {"yaw_offsets": True, "structure": provenance.scene_structure or "hierarchical"}
    cam = provenance.camera_yaw_offset_deg
    if cam is None:
        return out
    if math.isclose(cam, platform_of(scene, True).camera_yaw_offset_deg, abs_tol=1e-9):
        return out
    if math.isclose(cam, 0.0, abs_tol=1e-9):
        return {**out, "yaw_offsets": False}
    raise ConfigError(
        f"scene {scene}: the recordings ({', '.join(provenance.recordings)}) were made with a camera yaw offset of {cam:g} deg; "
        f"this simulator mounts scene {scene}'s camera at {platform_of(scene, True).camera_yaw_offset_deg:g} deg or straight, "
        "so the closed loop cannot rebuild their world: regenerate the recordings with this version and retrain"
    )


# ---------------------------------------------------------------------------------------------
# preprocessing and sampling


class FramePreprocessor:
    """Rendered views -> the policy's normalised input tensors, through training's own functions.

    See the module docstring for the chain. ``camera_jpeg_quality`` is the
    recorder's JPEG quality (``SimConfig.jpeg_quality``); the decode settings
    come from the run (:class:`SceneProvenance`).
    """

    def __init__(self, policy_cfg: NomadConfig, decode_cfg: DecodeConfig | None = None, camera_jpeg_quality: int | None = None) -> None:
        from sim.config import SimConfig
        from stages.decode.config import DecodeConfig
        from stages.decode.imaging import ImageProcessor
        from training.data import BatchAssembler

        self.policy_cfg = policy_cfg
        self.decode_cfg = decode_cfg or DecodeConfig()
        self.camera_jpeg_quality = int(camera_jpeg_quality or SimConfig().jpeg_quality)
        self._decode = ImageProcessor(self.decode_cfg)
        self._camera: dict[tuple[int, int], Any] = {}  # (w, h) -> ImageProcessor acting as the camera's encoder
        self._assembler = BatchAssembler(policy_cfg)
        self._cache: dict[bytes, np.ndarray] = {}
        #: frames actually encoded/decoded (the rest came from the cache)
        self.processed = 0

    def _camera_encoder(self, width: int, height: int) -> Any:
        from stages.decode.config import DecodeConfig
        from stages.decode.imaging import ImageProcessor

        enc = self._camera.get((width, height))
        if enc is None:
            # no crop, no resize: exactly the recorder's cv2 RGB->BGR + JPEG encode
            cfg = DecodeConfig(crop_aspect=None, image_width=width, image_height=height, jpeg_quality=self.camera_jpeg_quality)
            enc = self._camera[(width, height)] = ImageProcessor(cfg)
        return enc

    def frame_jpeg(self, image: np.ndarray) -> bytes:
        """One (H, W, 3) uint8 RGB view -> the JPEG bytes the frames table would hold for it."""
        from stages.decode.sources.base import EncodedImage, RawImage

        h, w = image.shape[:2]
        raw = RawImage(width=w, height=h, encoding="rgb8", step=w * 3, is_bigendian=False, data=np.ascontiguousarray(image).tobytes())
        camera_jpeg = self._camera_encoder(w, h).process(raw).jpeg
        return self._decode.process(EncodedImage(camera_jpeg, "jpeg")).jpeg

    def to_uint8(self, images: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) uint8 RGB views -> (N, 3, h, w) uint8 at the policy's image size (cached by content)."""
        from training.data import decode_images

        images = np.asarray(images, dtype=np.uint8)
        n = images.shape[0]
        prefix = repr(images.shape[1:]).encode()
        keys = [hashlib.blake2b(prefix + images[i].tobytes(), digest_size=16).digest() for i in range(n)]
        missing: dict[bytes, int] = {}  # digest -> first row showing that frame
        for i, k in enumerate(keys):
            if k not in self._cache and k not in missing:
                missing[k] = i
        new: dict[bytes, np.ndarray] = {}
        if missing:
            decoded = decode_images([self.frame_jpeg(images[i]) for i in missing.values()], self.policy_cfg.image_size)
            new = dict(zip(missing, decoded))
            self.processed += len(missing)
        # keep only this call's frames: the next step's context shares all but one of them
        self._cache = {k: new[k] if k in new else self._cache[k] for k in keys}
        out = np.empty((n, 3, *self.policy_cfg.image_size), dtype=np.uint8)
        for i, k in enumerate(keys):
            out[i] = self._cache[k]
        return out

    def __call__(self, images: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 RGB -> (N, 3, h, w) float, normalised as :class:`training.data.BatchAssembler` does."""
        import torch

        return self._assembler.normalise(torch.from_numpy(self.to_uint8(images)))


def noise_seed(policy_seed: int, scene: str) -> int:
    """The sampler's generator seed for one scene (same scheme as the trainer's test cases)."""
    return int(np.random.SeedSequence([int(policy_seed), *scene.encode()]).generate_state(1)[0])


class NomadSampler:
    """Context + goal images -> (n, 8, 2) waypoints in spacing units, odometry frame (the trainer's sampling).

    Callable as ``sampler(context (n, 4, H, W, 3) uint8, goals (n, H, W, 3)
    uint8)``, the interface :class:`SpacingUnitsPolicy` expects. Time spent
    is accumulated in :attr:`seconds` (``preprocess``, ``sample``) for the
    benchmark.
    """

    def __init__(
        self,
        model: NomadPolicy,
        cfg: NomadConfig,
        preprocess: FramePreprocessor,
        seed: int,
        diffusion: NomadDiffusion | None = None,
    ) -> None:
        import torch

        from policies.nomad.diffusion import NomadDiffusion

        self.model = model.eval()
        self.cfg = cfg
        self.preprocess = preprocess
        self.diffusion = diffusion or NomadDiffusion(cfg)
        self.device = next(model.parameters()).device
        self.generator = torch.Generator()
        self.reseed(seed)
        self.seconds = {"preprocess": 0.0, "sample": 0.0}
        self.calls = 0

    def reseed(self, seed: int) -> None:
        """Restart the noise stream (``seed`` as :func:`training.evaluate.evaluate_cases` seeds its generator)."""
        self.generator.manual_seed(int(seed))

    def sample_tensors(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Normalised obs (n, K, 3, h, w) and goal (n, 3, h, w) -> waypoints (n, T, 2), goal visible."""
        import torch

        with torch.no_grad():
            cond = self.model.encode(obs, goal, torch.zeros(obs.shape[0], dtype=torch.bool, device=obs.device))
            return self.diffusion.sample(self.model, cond, self.generator)

    def __call__(self, context: np.ndarray, goals: np.ndarray) -> np.ndarray:
        import time

        t0 = time.perf_counter()
        n, k = context.shape[:2]
        if k != self.cfg.num_context_frames:
            raise LearnedPolicyError(
                f"the policy takes {self.cfg.num_context_frames} context frames, the engine gave {k}; "
                f"set OnlineConfig.context_frames = {self.cfg.num_context_frames}"
            )
        h, w = self.cfg.image_size
        frames = self.preprocess(np.concatenate([context.reshape(n * k, *context.shape[2:]), goals]))
        obs = frames[: n * k].view(n, k, 3, h, w).to(self.device)
        goal = frames[n * k :].to(self.device)
        t1 = time.perf_counter()
        wp = self.sample_tensors(obs, goal)
        self.seconds["preprocess"] += t1 - t0
        self.seconds["sample"] += time.perf_counter() - t1
        self.calls += 1
        return wp.cpu().numpy()


@dataclass
class SceneSampling:
    """One scene's share of a :class:`MultiScenePolicy`: its preprocessing, output units and noise stream."""

    preprocess: FramePreprocessor
    spacing_m: float
    odom_yaw_offset_rad: float
    generator: torch.Generator


class MultiScenePolicy:
    """A learned policy over the episode slots of several scenes: one model forward per control step.

    Each scene gets what :class:`NomadSampler` inside a
    :class:`~evaluation.policy_api.SpacingUnitsPolicy` gives it alone -- its
    preprocessing, spacing, odometry rotation and own noise generator -- but
    the encoder and the noise network run once over the rows of all scenes.
    The engine names each slot's scene through :meth:`begin_scenes`. Time
    spent is accumulated in :attr:`seconds` (``preprocess``, ``sample``) and
    calls in :attr:`calls`, as :class:`NomadSampler` does.
    """

    uses_images = True

    def __init__(
        self,
        model: NomadPolicy,
        cfg: NomadConfig,
        diffusion: NomadDiffusion,
        scenes: Mapping[str, SceneSampling],
        name: str = "learned",
        goal_guidance: float = 1.0,
    ) -> None:
        self.model = model.eval()
        #: 1: goal-conditioned, as NoMaD deploys; 0: the goal masked (its exploration mode); else classifier-free guidance
        self.goal_guidance = float(goal_guidance)
        self.cfg = cfg
        self.diffusion = diffusion
        self.scenes = dict(scenes)
        self.name = name
        self.device = next(model.parameters()).device
        self._goals: np.ndarray | None = None
        self._slot_scene = np.zeros(0, dtype=object)
        self.seconds = {"preprocess": 0.0, "sample": 0.0}
        self.calls = 0

    def reset(self, goal_images: np.ndarray) -> None:
        self._goals = np.array(goal_images)  # a copy: set_goals writes into it

    def begin_scenes(self, scenes: Sequence[str]) -> None:
        unknown = sorted(set(scenes) - set(self.scenes))
        if unknown:
            raise LearnedPolicyError(f"policy {self.name!r} was set up for scenes {sorted(self.scenes)}, the engine gave it {unknown}")
        self._slot_scene = np.asarray(list(scenes), dtype=object)

    def set_goals(self, goal_images: np.ndarray, index: np.ndarray) -> None:
        assert self._goals is not None, "reset() first"
        self._goals[np.asarray(index)] = goal_images

    def _groups(self, index: np.ndarray) -> list[tuple[str, np.ndarray]]:
        """(scene, rows of ``index`` in that scene), scenes in order of first appearance, rows in slot order."""
        of_row = self._slot_scene[index]
        return [(str(s), np.flatnonzero(of_row == s)) for s in dict.fromkeys(of_row)]

    def _inputs(self, context: np.ndarray, index: np.ndarray, groups: list[tuple[str, np.ndarray]]) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised obs (n, K, 3, h, w) and goal (n, 3, h, w) of the rows in group order, each through its scene's preprocessing."""
        import torch

        assert self._goals is not None, "reset() first"
        k = context.shape[1]
        h, w = self.cfg.image_size
        obs, goal = [], []
        for scene, rows in groups:
            m = len(rows)
            frames = self.scenes[scene].preprocess(np.concatenate([context[rows].reshape(m * k, *context.shape[2:]), self._goals[index[rows]]]))
            obs.append(frames[: m * k].view(m, k, 3, h, w))
            goal.append(frames[m * k :])
        return torch.cat(obs).to(self.device), torch.cat(goal).to(self.device)

    def act(self, context: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        import time

        import torch

        assert context is not None, "this policy needs images"
        t0 = time.perf_counter()
        index = np.asarray(index)
        if context.shape[1] != self.cfg.num_context_frames:
            raise LearnedPolicyError(
                f"the policy takes {self.cfg.num_context_frames} context frames, the engine gave {context.shape[1]}; "
                f"set OnlineConfig.context_frames = {self.cfg.num_context_frames}"
            )
        groups = self._groups(index)
        obs, goal = self._inputs(context, index, groups)
        t1 = time.perf_counter()
        with torch.no_grad():
            n, w = obs.shape[0], self.goal_guidance
            cond = self.model.encode(obs, goal, torch.full((n,), w == 0.0, dtype=torch.bool, device=obs.device))
            uncond = None if w in (0.0, 1.0) else self.model.encode(obs, goal, torch.ones(n, dtype=torch.bool, device=obs.device))
            streams = [(len(rows), self.scenes[scene].generator) for scene, rows in groups]
            wp = self.diffusion.sample_groups(self.model, cond, streams, uncond, w).cpu().numpy()
        out = np.empty((len(index), wp.shape[1], 2))
        start = 0
        for scene, rows in groups:  # back to metres in the base frame, scene by scene
            sc = self.scenes[scene]
            part = np.asarray(wp[start : start + len(rows)], dtype=np.float64)
            out[rows] = spacing_units_to_base(part, sc.spacing_m, sc.odom_yaw_offset_rad)
            start += len(rows)
        self.seconds["preprocess"] += t1 - t0
        self.seconds["sample"] += time.perf_counter() - t1
        self.calls += 1
        return out


# ---------------------------------------------------------------------------------------------
# a loaded run -> per-scene policies


@dataclass(frozen=True)
class SceneSetup:
    """How a run's policy is deployed in one scene; all of it enters the stored settings."""

    scene: str
    trained_on: bool
    spacing_m: float
    spacing_source: str  # "trained" (results.parquet), "train.waypoint_spacing" or "platform"
    odom_yaw_offset_deg: float  # the recordings' (else the platform's) odometry offset + decode's yaw_offset
    provenance: SceneProvenance
    #: where the odometry offset comes from: "recordings" (their metadata) or "platform" (unknown there)
    odom_yaw_source: str = "platform"

    def to_dict(self) -> dict[str, Any]:
        p = self.provenance
        d = p.decode
        return {
            "trained_on": self.trained_on,
            "spacing_m": self.spacing_m,
            "spacing_source": self.spacing_source,
            "odom_yaw_offset_deg": self.odom_yaw_offset_deg,
            "odom_yaw_source": self.odom_yaw_source,
            "preprocessing": {
                "source": p.source,
                "decode": {k: d.get(k) for k in ("crop_aspect", "image_width", "image_height", "jpeg_quality", "jpeg_passthrough", "fast_jpeg_downscale", "yaw_offset")},
                "camera_jpeg_quality": p.camera_jpeg_quality,
            },
        }


def scene_setup(run: RunDir, spec: RunSpec, scene: str) -> SceneSetup:
    """Spacing, odometry yaw offset and preprocessing of ``scene`` for this run (``scene`` a simulator scene)."""
    from sim.themes import theme
    from training.results import ResultsTable

    pl = theme(scene).platform
    prov = scene_provenance(run, spec, scene)
    trained = ResultsTable(run.results_parquet, run.results_json).waypoint_spacing()
    overrides = dict(spec.train.get("waypoint_spacing", {}) or {})
    if scene in trained:
        spacing, source = trained[scene], "trained"
    elif scene in overrides:
        spacing, source = float(overrides[scene]), "train.waypoint_spacing"
    else:
        spacing, source = float(pl.metric_waypoint_spacing), "platform"
    decode_offset_rad = float(prov.decode.get("yaw_offset", 0.0) or 0.0)
    if prov.odom_yaw_offset_deg is not None:  # what the labels were recorded with (e.g. 0 with SimConfig.yaw_offsets off)
        odom_deg, odom_source = float(prov.odom_yaw_offset_deg), "recordings"
    else:
        odom_deg, odom_source = float(pl.odom_yaw_offset_deg), "platform"
    offset_deg = odom_deg + math.degrees(decode_offset_rad)
    return SceneSetup(scene, scene in spec.scenes, spacing, source, offset_deg, prov, odom_source)


@dataclass
class LoadedRun:
    """A run's EMA policy at one stage, ready to be deployed in any simulator scene."""

    run: RunDir
    spec: RunSpec
    checkpoint: Path
    stage: int
    model: NomadPolicy
    cfg: NomadConfig
    diffusion: NomadDiffusion

    def policy(self, setup: SceneSetup, policy_seed: int = 0) -> SpacingUnitsPolicy:
        """The scene's closed-loop policy: sampler + spacing + odometry rotation, named after the method."""
        pre = FramePreprocessor(self.cfg, setup.provenance.decode_config(), setup.provenance.camera_jpeg_quality)
        sampler = NomadSampler(self.model, self.cfg, pre, noise_seed(policy_seed, setup.scene), self.diffusion)
        return SpacingUnitsPolicy(sampler, setup.spacing_m, name=self.spec.method, odom_yaw_offset_rad=math.radians(setup.odom_yaw_offset_deg))

    def scenes_policy(self, setups: Sequence[SceneSetup], policy_seed: int = 0, goal_guidance: float = 1.0) -> MultiScenePolicy:
        """One policy for all ``setups``' scenes, each as :meth:`policy` would deploy it (same noise seed); see :class:`MultiScenePolicy`."""
        import torch

        parts = {}
        for setup in setups:
            gen = torch.Generator()
            gen.manual_seed(noise_seed(policy_seed, setup.scene))
            pre = FramePreprocessor(self.cfg, setup.provenance.decode_config(), setup.provenance.camera_jpeg_quality)
            parts[setup.scene] = SceneSampling(pre, setup.spacing_m, math.radians(setup.odom_yaw_offset_deg), gen)
        return MultiScenePolicy(self.model, self.cfg, self.diffusion, parts, name=self.spec.method, goal_guidance=goal_guidance)


def load_run_model(run_dir: Path, stage: int | None = None, device: str = "cpu") -> LoadedRun:
    """Open ``run_dir``, pick its checkpoint (final stage unless ``stage``) and load the EMA policy."""
    from policies.nomad.diffusion import NomadDiffusion

    run, spec = open_run(run_dir)
    path, st = select_checkpoint(run, spec, stage)
    model, cfg = load_ema_policy(path, spec, device)
    return LoadedRun(run, spec, path, st, model, cfg, NomadDiffusion(cfg))


def check_sim_scene(scene: str, run: RunDir) -> str:
    """``scene`` as a simulator scene id, or an error: closed-loop evaluation needs the built-in simulator."""
    from sim.themes import SCENE_IDS

    sid = str(scene).strip().upper()
    if sid not in SCENE_IDS:
        raise LearnedPolicyError(
            f"{run.path}: scene {scene!r} is not a simulator scene; closed-loop evaluation runs in the built-in "
            f"simulator ({', '.join(SCENE_IDS)}): pass --scenes with those"
        )
    return sid


def load_run_policy(run_dir: Path, scene: str, stage: int | None = None, policy_seed: int = 0, device: str = "cpu") -> SpacingUnitsPolicy:
    """The learned policy of a run for one scene (loads the checkpoint; use :func:`load_run_model` for several scenes)."""
    loaded = load_run_model(run_dir, stage, device)
    sid = check_sim_scene(scene, loaded.run)
    return loaded.policy(scene_setup(loaded.run, loaded.spec, sid), policy_seed)


# ---------------------------------------------------------------------------------------------
# evaluation with stored, reusable results


@dataclass
class RunEvaluation:
    """A planned online evaluation of one run: its settings, their key, and where results go.

    Planning is cheap (no model is built, no episode drawn), so callers can
    ask :meth:`cached` before paying for :meth:`run_episodes`.
    """

    run: RunDir
    spec: RunSpec
    checkpoint: Path
    stage: int
    scenes: list[str]
    setups: dict[str, SceneSetup]
    episode_configs: dict[str, EpisodeConfig]
    config: OnlineConfig
    policy_seed: int
    settings: dict[str, Any] = field(default_factory=dict)
    key: str = ""
    device: str = "cpu"
    #: scene -> what could not be read back of how its training recordings were made, and was assumed
    #: (kept out of the settings, so the results' key and the stored results stay as they were)
    guesses: dict[str, list[str]] = field(default_factory=dict)

    def warnings(self) -> list[str]:
        """One line per assumption, naming its scenes: a world or preprocessing assumed rather than read from the run's inputs."""
        by_reason: dict[str, list[str]] = {}
        for scene, reasons in self.guesses.items():
            for why in reasons:
                by_reason.setdefault(why, []).append(scene)
        return [f"{self.spec.run_id} scene {','.join(scenes)}: {why}" for why, scenes in by_reason.items()]

    @property
    def out_dir(self) -> Path:
        return self.run.path / ONLINE_DIR

    @property
    def unseen_scenes(self) -> list[str]:
        return [s for s in self.scenes if not self.setups[s].trained_on]

    @property
    def kept_dir(self) -> Path:
        """Where these settings' results are kept beside the run's current ones (see ``BY_SETTINGS_DIR``)."""
        return self.out_dir / BY_SETTINGS_DIR / self.key

    def cached(self) -> OnlineResults | None:
        """The stored results if they were computed with exactly these settings.

        Results kept from an earlier evaluation under these settings become the run's current
        ones again (written into :attr:`out_dir`), as if they had just been computed.
        """
        res = self._stored(self.out_dir)
        if res is None:
            res = self._stored(self.kept_dir)
            if res is not None:
                self._write(res, self.out_dir)
        return res

    def check_writable(self) -> None:
        """A LearnedPolicyError now unless both result folders can be written, before any episode is driven.

        Why: the results are written after every episode has run; a file where ``online/``,
        ``online/by_settings/`` or this key's folder should be (or a read-only run folder) ended
        there in a NotADirectoryError / FileExistsError / PermissionError traceback, the episodes lost.
        """
        _refuse_files_where_results_go(self.out_dir, self.out_dir / BY_SETTINGS_DIR, self.kept_dir)
        for folder in (self.out_dir, self.kept_dir):
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise LearnedPolicyError(f"cannot create {folder} for the run's online results ({exc.strerror}): make {self.run.path} writable, then rerun") from None

    def _write(self, res: OnlineResults, folder: Path) -> None:
        """``res.write(folder)``, a failure to write a LearnedPolicyError naming the folder (never a traceback)."""
        try:
            res.write(folder)
        except OSError as exc:
            raise LearnedPolicyError(f"cannot write the run's online results into {folder} ({exc.strerror or exc}): make it writable, then rerun") from None

    def _stored(self, folder: Path) -> OnlineResults | None:
        res = OnlineResults.read(folder)
        if res is None or res.config.get("learned", {}).get("key") != self.key:
            return None
        return res

    def run_episodes(self, episode_sets: Mapping[str, EpisodeSet] | None = None, progress: Progress | None = None) -> OnlineResults:
        """Drive the episodes (no reuse), write the results into :attr:`out_dir` and :attr:`kept_dir`, return them."""
        for s, es in (episode_sets or {}).items():
            if s in self.episode_configs and es.config != self.episode_configs[s]:
                raise ConfigError(
                    f"episode set of scene {s} was drawn with {es.config.to_dict()}, this evaluation plans "
                    f"{self.episode_configs[s].to_dict()}: pass matching episode_configs or no episode_sets"
                )
        from policies.nomad.diffusion import NomadDiffusion

        self.check_writable()
        model, cfg = load_ema_policy(self.checkpoint, self.spec, self.device)
        loaded = LoadedRun(self.run, self.spec, self.checkpoint, self.stage, model, cfg, NomadDiffusion(cfg))
        if self.config.context_frames != loaded.cfg.num_context_frames:
            raise ConfigError(
                f"OnlineConfig.context_frames is {self.config.context_frames}, the run's policy takes "
                f"{loaded.cfg.num_context_frames} frames: plan the evaluation with plan_run_evaluation, which sets it from the run"
            )
        first = self.scenes[0]
        out = OnlineResults(config={"engine": self.config.to_dict(), "episodes": self.episode_configs[first].to_dict(), "learned": self.settings})
        sets = [(episode_sets or {}).get(scene) or make_episodes(scene, self.episode_configs[scene]) for scene in self.scenes]
        per_scene = run_scenes(sets, self._policies(loaded, sets), self.config, self.spec.method)
        for scene, es in zip(self.scenes, sets):
            if progress is not None:
                progress(scene, per_scene[es.scene])
            out.extend(per_scene[es.scene])
        self._write(out, self.out_dir)
        self._write(out, self.kept_dir)
        return out

    def _policies(self, loaded: LoadedRun, sets: Sequence[EpisodeSet]) -> dict[str, MultiScenePolicy]:
        """Scene -> policy: one policy object for all scenes of a camera size (a policy's context is one array)."""
        by_size: dict[tuple[int, int], list[EpisodeSet]] = {}
        for es in sets:
            by_size.setdefault((es.world.camera.width, es.world.camera.height), []).append(es)
        out: dict[str, MultiScenePolicy] = {}
        for group in by_size.values():
            policy = loaded.scenes_policy([self.setups[es.scene] for es in group], self.policy_seed, self.config.goal_guidance)
            out.update(dict.fromkeys([es.scene for es in group], policy))
        return out


def _refuse_files_where_results_go(*folders: Path) -> None:
    for folder in folders:
        if folder.exists() and not folder.is_dir():
            raise LearnedPolicyError(f"{folder} is a file, where the run's online results go: move it away, then rerun")


def plan_run_evaluation(
    run_dir: Path,
    scenes: Sequence[str] | None = None,
    episodes_per_scene: int | None = None,
    config: OnlineConfig | None = None,
    *,
    stage: int | None = None,
    seed: int | None = None,
    episode_seed: int = 0,
    policy_seed: int = 0,
    episode_configs: Mapping[str, EpisodeConfig] | None = None,
    episode_config: EpisodeConfig | None = None,
    device: str = "cpu",
) -> RunEvaluation:
    """Resolve everything an online evaluation of ``run_dir`` depends on, without running it.

    ``scenes`` default to the run's training scenes; other simulator scenes
    are allowed and marked ``trained_on: false`` in the settings.
    ``seed`` is the simulator seed of the worlds; None takes each scene's
    recordings' seed from their metadata (0 when unknown), so episodes run in
    the worlds the run was trained in; the worlds' camera mount and structure
    also follow the recordings (:func:`world_settings`). ``episode_configs`` fixes the episode
    config of some scenes outright (callers sharing episode sets across runs);
    ``episode_config`` is the template of the others (leg durations, goal
    distance; its seed, size, world settings and count are filled in here).
    """
    if policy_seed < 0:
        raise ConfigError(f"--policy-seed must be >= 0, got {policy_seed} (it seeds NumPy's SeedSequence, which takes non-negative integers)")
    run, spec = open_run(run_dir)
    path, st = select_checkpoint(run, spec, stage)
    results_dir = run.path / ONLINE_DIR
    _refuse_files_where_results_go(results_dir, results_dir / BY_SETTINGS_DIR)  # now, not after every episode is driven
    cfg = config or OnlineConfig()
    policy_cfg = NomadConfig.from_dict(spec.policy)
    if cfg.goal_guidance != 1.0 and policy_cfg.goal_mask_prob == 0.0:
        # guidance other than 1 reads the goal-masked mode (0: it alone), which such a run never trained:
        # the episodes would drive an untrained context vector and look like measured results
        raise ConfigError(
            f"run {spec.run_id} was trained with policy.goal_mask_prob=0, so its goal-masked mode is untrained and "
            f"goal_guidance {cfg.goal_guidance:g} (--goal-guidance) would drive with it: use 1, or a run trained with goal masking"
        )
    frames = policy_cfg.num_context_frames
    if cfg.context_frames != frames:
        # the window is the policy's, not a deployment choice: a run trained with another context_size
        # (policy.context_size=0: the current view alone) is driven with its own
        cfg = replace(cfg, context_frames=frames)
    names = [check_sim_scene(s, run) for s in (scenes if scenes is not None else spec.scenes)]
    names = list(dict.fromkeys(names))
    if not names:
        raise ConfigError("no scenes to evaluate: pass at least one simulator scene")
    setups = {s: scene_setup(run, spec, s) for s in names}
    base = episode_config or EpisodeConfig()
    if episodes_per_scene is not None:
        base = replace(base, episodes_per_scene=int(episodes_per_scene))
    known_seeds = [p.provenance.sim_seed for p in setups.values() if p.provenance.sim_seed is not None]
    ecfgs: dict[str, EpisodeConfig] = {}
    guesses: dict[str, list[str]] = {}
    for s in names:
        prov = setups[s].provenance
        if episode_configs is not None and s in episode_configs:
            ecfgs[s] = episode_configs[s]
            fixed, own = ecfgs[s].world_settings(), world_settings(s, prov)
            if (prov.camera_yaw_offset_deg is not None or prov.scene_structure is not None) and fixed != own:
                raise ConfigError(
                    f"run {spec.run_id}: scene {s}'s episodes are fixed in a world with {fixed}, but the run's recordings "
                    f"were made in one with {own}: evaluate runs trained on differently generated recordings separately"
                )
            if seed is None and prov.sim_seed is not None and prov.sim_seed != ecfgs[s].seed:
                guesses.setdefault(s, []).append(
                    f"its recordings were generated with simulator seed {prov.sim_seed}, and it drives the episodes shared "
                    f"with the first run, in the worlds of seed {ecfgs[s].seed}: worlds it was not trained in; evaluate it "
                    "on its own to drive it in its own worlds"
                )
            continue
        scene_seed = seed if seed is not None else (prov.sim_seed if prov.sim_seed is not None else (known_seeds[0] if known_seeds else 0))
        if seed is None and prov.sim_seed is None and not known_seeds:
            guesses.setdefault(s, []).append(
                "the simulator seed of the training recordings is unreadable (recordings moved or deleted, or the run is "
                "outside its store), so the episodes run in the worlds of seed 0, which may not be the ones trained in: "
                "pass --seed with the seed `sim generate` was given"
            )
        if prov.source == "defaults":
            guesses.setdefault(s, []).append(
                "the decode settings of the training frames are unreadable (the run is outside its store, or its entries "
                "were removed), so the policy sees frames preprocessed with decode's defaults"
            )
        w, h = prov.camera_size or (base.image_width, base.image_height)
        ecfgs[s] = replace(
            base, seed=int(scene_seed), episode_seed=int(episode_seed), image_width=w, image_height=h, **world_settings(s, prov),
        )
    settings: dict[str, Any] = {
        "version": LEARNED_EVAL_VERSION,
        "engine_version": ENGINE_VERSION,
        "run_id": spec.run_id,
        "method": spec.method,
        "run_scenes": list(spec.scenes),
        "checkpoint": {"file": path.name, "stage": st, "stage_scene": spec.scenes[st - 1], "sha256": sha256_file(path)},
        "scenes": names,
        "unseen_scenes": [s for s in names if not setups[s].trained_on],
        "engine": cfg.to_dict(),
        # the noise rows follow the batch, so for a learned policy the batch size matters
        "batch_size": cfg.batch_size,
        "episodes": {s: ecfgs[s].to_dict() for s in names},
        "policy_seed": int(policy_seed),
        "per_scene": {s: setups[s].to_dict() for s in names},
    }
    from pipeline.keys import content_key

    settings["key"] = content_key(_key_content(settings))
    return RunEvaluation(run, spec, path, st, names, setups, ecfgs, cfg, int(policy_seed), settings, settings["key"], device, guesses)


#: per-scene settings that only say where a value came from (the value itself is keyed)
_DESCRIPTIVE = ("odom_yaw_source",)


def _key_content(settings: Mapping[str, Any]) -> dict[str, Any]:
    """What the results key hashes: the settings without the key and the descriptive per-scene fields.

    Leaving those out keeps the key of results computed before they existed
    (same numbers, same key); a run whose deployment changes with them
    (recordings without yaw offsets: another odometry offset, another world)
    gets a new key through the changed values.
    """
    out = {k: v for k, v in settings.items() if k != "key"}
    out["per_scene"] = {s: {k: v for k, v in d.items() if k not in _DESCRIPTIVE} for s, d in settings["per_scene"].items()}
    return out


def evaluate_run_online(
    run_dir: Path,
    scenes: Sequence[str] | None = None,
    episodes_per_scene: int | None = None,
    config: OnlineConfig | None = None,
    force: bool = False,
    progress: Progress | None = None,
    *,
    stage: int | None = None,
    seed: int | None = None,
    episode_seed: int = 0,
    policy_seed: int = 0,
    episode_sets: Mapping[str, EpisodeSet] | None = None,
    episode_config: EpisodeConfig | None = None,
    device: str = "cpu",
) -> OnlineResults:
    """Closed-loop results of a run's learned policy, from ``<run_dir>/online/`` when current, else computed.

    See :func:`plan_run_evaluation` for the arguments; ``episode_sets``
    reuses already drawn episodes (their configs then define the episodes).
    ``force`` recomputes even when stored results match. ``progress(scene,
    results)`` is called with each computed scene's results, in scene order,
    once the batch of all scenes has run (not for reused results).
    """
    fixed = {s: es.config for s, es in episode_sets.items()} if episode_sets else None
    plan = plan_run_evaluation(
        run_dir, scenes, episodes_per_scene, config, stage=stage, seed=seed, episode_seed=episode_seed,
        policy_seed=policy_seed, episode_configs=fixed, episode_config=episode_config, device=device,
    )
    if not force:
        cached = plan.cached()
        if cached is not None:
            return cached
    return plan.run_episodes(episode_sets, progress)
