"""What training reads from the artifact store, and how samples become tensors.

Training is a pure consumer: it plans the stages it needs through the same
:class:`pipeline.runner.Runner` the CLI uses, takes the committed entries and
never builds one. A missing entry stops the run with the command that builds
it (:class:`MissingArtifactsError`).

Each scene's frames are JPEG-decoded and resized *once* into a uint8 array
(N, 3, H, W) kept in memory for the whole run (``cpu`` preset, 32x32: 3 KB a
frame, under 3 MB a demo scene; ``paper``, 96x96: 27 KB, ~25 MB), so a training step only gathers rows and normalises B x 5 images.
Replayed samples of earlier scenes are gathered from those same arrays:
memories hold references, the pixels stay in the store's frames.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from pipeline.errors import ConfigError, HyperdcmError, MissingArtifactsError, UnknownStageError
from pipeline.runner import Runner
from pipeline.store import Entry
from policies.nomad.batch import NomadBatch
from policies.nomad.config import NomadConfig
from training.samples import SceneFrames, build_anchors, resolve_spacing

#: the columns of a decode entry that training reads
TRAINING_FRAME_COLUMNS = ["recording", "trajectory", "frame", "image", "x", "y", "yaw", "split"]


@dataclass
class SceneInputs:
    """The committed entries one scene contributes, one per recording, in config order."""

    scene: str
    frames: list[Entry]
    embeddings: list[Entry] = field(default_factory=list)

    @property
    def keys(self) -> list[str]:
        return [e.key for e in (*self.frames, *self.embeddings)]


def extract_command(scenes: Sequence[str], stage_overrides: Sequence[str] = ()) -> str:
    """The command that builds what training reads, with the stage ``--set`` overrides the train command was given."""
    import shlex

    sets = "".join(f" --set {shlex.quote(text)}" for text in stage_overrides)
    return f"hyperdcm-pipe run extract --scene {','.join(scenes)}{sets}"


def resolve_inputs(runner: Runner, scenes: Sequence[str], embedding_stage: str | None) -> dict[str, SceneInputs]:
    """The frames (and, if asked, embedding) entries of every scene; error if any is missing."""
    stages = ["decode"] + ([embedding_stage] if embedding_stage else [])
    try:
        plan = runner.plan(stages, scenes)
    except UnknownStageError:
        raise MissingArtifactsError(
            f"this method reads the '{embedding_stage}' stage, which is not registered in this installation; "
            "add it to stages.STAGE_SPECS (or a [project] plugin) and run "
            f"`{extract_command(scenes, runner.config.stage_overrides)}`"
        ) from None
    out = {s: SceneInputs(s, []) for s in scenes}
    missing: dict[str, list[str]] = {}
    first: dict[tuple[str, str], str] = {}  # (scene, frames key) -> the recording that gave it
    for node in plan.nodes:
        if node.stage not in stages:
            continue
        if node.stage == "decode":
            # entries are keyed by content: two recordings with one key are one recording under two names,
            # known from the plan, so said before "missing" sends the user to build them first
            twin = first.setdefault((node.unit.scene, node.key), node.unit.recording)
            if twin != node.unit.recording:
                raise ConfigError(
                    f"scene {node.unit.scene}: recordings {twin} and {node.unit.recording} hold the same content "
                    f"(frames entry {node.key[:12]}), so training would read their frames twice; "
                    f"remove one of them from scenes.{node.unit.scene}.recordings"
                )
        if node.status != "HIT" or node.entry is None:
            missing.setdefault(node.unit.scene, []).append(f"{node.stage}[{node.unit.recording}]")
            continue
        inputs = out[node.unit.scene]
        (inputs.frames if node.stage == "decode" else inputs.embeddings).append(node.entry)
    if missing:
        lines = [f"scene {s}: {len(v)} missing ({', '.join(v[:3])}{', ...' if len(v) > 3 else ''})" for s, v in missing.items()]
        need = list(missing)
        raise MissingArtifactsError(
            "training reads artifacts and builds none; "
            + "; ".join(lines)
            + f". Build them with `{extract_command(need, runner.config.stage_overrides)}`, then rerun the same train command"
        )
    return out


def decode_images(jpegs: Sequence[bytes], size: tuple[int, int]) -> np.ndarray:
    """JPEG bytes -> (N, 3, H, W) uint8 RGB resized to ``size`` = (H, W) with area interpolation."""
    import cv2

    h, w = size
    out = np.empty((len(jpegs), 3, h, w), dtype=np.uint8)
    for i, b in enumerate(jpegs):
        img = cv2.imdecode(np.frombuffer(b, dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise HyperdcmError(f"frame {i}: image bytes are not a decodable JPEG; run `hyperdcm-pipe cache verify`")
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        out[i] = img[:, :, ::-1].transpose(2, 0, 1)
    return out


def split_lengths(inputs: SceneInputs) -> tuple[list[int], list[int]]:
    """Frame counts of the scene's (train, test) trajectories, read from the frame tables without their images:
    enough to tell, before any training, that a scene can give no sample."""
    train: list[int] = []
    test: list[int] = []
    for e in inputs.frames:
        t = e.read(["trajectory", "split"])
        traj = t.column("trajectory").to_numpy().astype(np.int64)
        is_train = np.asarray(t.column("split").to_pylist(), dtype=object) == "train"
        for target, mask in ((train, is_train), (test, ~is_train)):
            if mask.any():
                target.extend(np.unique(traj[mask], return_counts=True)[1].tolist())
    return train, test


def load_scene(
    inputs: SceneInputs,
    index: int,
    cfg: NomadConfig,
    spacing_overrides: Mapping[str, float],
    embedding_column: str | None = None,
) -> tuple[SceneFrames, np.ndarray | None]:
    """The scene's frames (images decoded and resized) and, if asked, a float64 (N, D) embedding per frame."""
    from schemas.embeddings import vectors

    tables = [e.read(TRAINING_FRAME_COLUMNS) for e in inputs.frames]
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("traj", "frame", "x", "y", "yaw", "train", "recording")}
    jpegs: list[bytes] = []
    keys: list[tuple[str, int, int]] = []  # (recording, trajectory, frame) of every row, for the embedding join
    traj_base = 0
    for t in tables:
        traj = t.column("trajectory").to_numpy().astype(np.int64)
        frame = t.column("frame").to_numpy().astype(np.int64)
        order = np.lexsort((frame, traj))
        traj, frame = traj[order], frame[order]
        # dense trajectory ids, unique across the scene's recordings
        _, dense = np.unique(traj, return_inverse=True)
        cols["traj"].append(dense + traj_base)
        traj_base += int(dense.max()) + 1 if len(dense) else 0
        cols["frame"].append(frame)
        for c in ("x", "y", "yaw"):
            cols[c].append(t.column(c).to_numpy()[order])
        cols["train"].append(np.asarray(t.column("split").to_pylist(), dtype=object)[order] == "train")
        cols["recording"].append(np.asarray(t.column("recording").to_pylist(), dtype=object)[order])
        images = t.column("image").to_pylist()
        jpegs.extend(images[i] for i in order)
        rec = cols["recording"][-1]
        keys.extend((str(rec[i]), int(traj[i]), int(frame[i])) for i in range(len(order)))
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    xy = np.stack([cat["x"], cat["y"]], axis=1).astype(np.float64)
    traj = cat["traj"].astype(np.int32)
    scene = SceneFrames(
        name=inputs.scene,
        index=index,
        images=decode_images(jpegs, cfg.image_size),
        traj=traj,
        frame=cat["frame"].astype(np.int32),
        xy=xy,
        yaw=cat["yaw"].astype(np.float64),
        train=cat["train"].astype(bool),
        recording=cat["recording"],
        spacing=resolve_spacing(inputs.scene, xy, traj, spacing_overrides),
    )
    build_anchors(scene, cfg)
    if embedding_column is None:
        return scene, None
    lookup: dict[tuple[str, int, int], np.ndarray] = {}
    for e in inputs.embeddings:
        t = e.read(["recording", "trajectory", "frame", embedding_column])
        vec = vectors(t, embedding_column).astype(np.float64)
        for i, key in enumerate(zip(t.column("recording").to_pylist(), t.column("trajectory").to_pylist(), t.column("frame").to_pylist())):
            lookup[key] = vec[i]
    try:
        emb = np.stack([lookup[k] for k in keys])
    except KeyError as exc:
        raise MissingArtifactsError(
            f"scene {inputs.scene}: the embedding entries do not cover frame {exc.args[0]}; they were built from other "
            f"frames. Rebuild with `{extract_command([inputs.scene])}`"
        ) from None
    return scene, emb


def shift_heading(obs: np.ndarray, actions: np.ndarray, shifts: np.ndarray, focal_px: float) -> None:
    """Make each sample one whose robot faced atan(k / f) further left (k < 0: right), in place.

    A pure turn of a pinhole camera moves the image sideways by about f tan(turn) pixels (the
    scene moves right when the robot turns left); the edge column fills what comes into view. The
    route ahead, unchanged in the world, then lies rotated by -turn in the robot's frame, so the
    labels become the turn back onto it: states off the recorded heading with corrective labels,
    as a camera mounted turned on the recording robot would give (Bojarski et al. 2016 use side cameras).
    obs (B, K, 3, H, W) uint8, actions (B, T, 2) in the robot's frame, shifts (B,) int.
    """
    for k in np.unique(shifts[shifts != 0]).tolist():
        rows = np.flatnonzero(shifts == k)
        view = obs[rows]
        if k > 0:
            view[..., k:] = view[..., :-k].copy()
            view[..., :k] = view[..., k : k + 1]
        else:
            view[..., :k] = view[..., -k:].copy()
            view[..., k:] = view[..., k - 1 : k]
        obs[rows] = view
        turn = -math.atan(k / focal_px)
        c, s = math.cos(turn), math.sin(turn)
        x, y = actions[rows, :, 0].copy(), actions[rows, :, 1].copy()
        actions[rows, :, 0] = c * x - s * y
        actions[rows, :, 1] = s * x + c * y


class BatchAssembler:
    """Samples (frame references) -> a :class:`NomadBatch` of normalised float tensors."""

    def __init__(self, cfg: NomadConfig, device: torch.device | str = "cpu") -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.scenes: dict[int, SceneFrames] = {}
        self._images: dict[int, np.ndarray] = {}
        self._mean = torch.tensor(cfg.image_mean, dtype=torch.float32).view(1, 3, 1, 1) * 255.0
        self._std = torch.tensor(cfg.image_std, dtype=torch.float32).view(1, 3, 1, 1) * 255.0

    def add_scene(self, scene: SceneFrames) -> None:
        self.scenes[scene.index] = scene
        self._images[scene.index] = np.ascontiguousarray(scene.images)

    def normalise(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) uint8 RGB -> ImageNet-normalised float on the device.

        Public so that closed-loop evaluation (:mod:`evaluation.learned_policy`)
        feeds camera images through exactly the transform training uses.
        """
        # in place on a fresh float copy: the same two operations, without two more batch-sized buffers
        return images.to(torch.float32, copy=True).sub_(self._mean).div_(self._std).to(self.device)

    def assemble(self, samples: np.ndarray, goal_mask: np.ndarray, split: str = "train", shifts: np.ndarray | None = None) -> NomadBatch:
        """Gather the context/goal images and labels of ``samples`` (in their order).

        ``shifts`` (one int per sample, :attr:`NomadConfig.yaw_augment_px`): simulated heading errors, see
        :func:`shift_heading`.
        """
        k = self.cfg.num_context_frames
        h, w = self.cfg.image_size
        b = len(samples)
        # uint8 rows gathered in NumPy: torch's advanced indexing and index_put on uint8 took
        # 25-30x longer for the same copies (about 1 ms of a 100 ms step; benchmarks/bench_train.py)
        obs = np.empty((b, k, 3, h, w), dtype=np.uint8)
        goal = np.empty((b, 3, h, w), dtype=np.uint8)
        actions = np.empty((b, self.cfg.len_traj_pred, 2), dtype=np.float32)
        for s in np.unique(samples["scene"]):
            sel = np.flatnonzero(samples["scene"] == s)
            scene = self.scenes[int(s)]
            assert scene.anchors is not None
            anchors = scene.anchors[split]
            idx = samples["anchor"][sel]
            images = self._images[int(s)]
            obs[sel] = images[anchors.context[idx].reshape(-1)].reshape(len(sel), k, 3, h, w)
            goal[sel] = images[samples["goal"][sel]]
            actions[sel] = anchors.actions[idx]
        if shifts is not None and np.any(shifts):
            shift_heading(obs, actions, np.asarray(shifts), self.cfg.focal_px)
        return NomadBatch(
            obs=self.normalise(torch.from_numpy(obs).view(b * k, 3, h, w)).view(b, k, 3, h, w),
            goal=self.normalise(torch.from_numpy(goal)),
            actions=torch.from_numpy(actions).to(self.device),
            distance=torch.from_numpy(samples["distance"].astype(np.float32)).to(self.device),
            action_mask=torch.from_numpy(samples["action_mask"].astype(np.float32)).to(self.device),
            goal_mask=torch.from_numpy(np.asarray(goal_mask, dtype=bool)).to(self.device),
        )

    def anchor_rows(self, samples: np.ndarray, split: str = "train") -> list[tuple[int, np.ndarray]]:
        """(scene index, frame rows of the current frames) per scene present in ``samples``."""
        out = []
        for s in np.unique(samples["scene"]):
            scene = self.scenes[int(s)]
            assert scene.anchors is not None
            out.append((int(s), scene.anchors[split].rows[samples["anchor"][samples["scene"] == s]]))
        return out
