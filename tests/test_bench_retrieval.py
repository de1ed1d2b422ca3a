"""The nearest-neighbour sampler of benchmarks/retrieval_policy.py on hand-made frames: it returns the
label of the training (view, goal) pair nearest the query, with goals only where training draws them."""

from __future__ import annotations

from types import ModuleType

import numpy as np
import pytest

from tests.conftest import load_benchmark


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    return load_benchmark("retrieval_policy")


class _Identity:
    """Stands in for FramePreprocessor: (n, H, W, 3) views -> (n, 3, H, W), no JPEG round trip."""

    def to_uint8(self, images: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(images).transpose(0, 3, 1, 2))


def _scene() -> object:
    from policies.nomad.config import NomadConfig
    from training.samples import SceneFrames, build_anchors

    rng = np.random.default_rng(0)
    n, frames = 2, 20  # two straight trajectories, one along +x, one curving left
    t = np.arange(frames, dtype=float)
    xy = np.concatenate([np.stack([t, 0 * t], 1), np.stack([t, 0.02 * t**2], 1)])
    yaw = np.concatenate([0 * t, np.arctan(0.04 * t)])
    scene = SceneFrames(
        name="A", index=0, images=rng.integers(0, 256, (n * frames, 3, 8, 8), dtype=np.uint8),
        traj=np.repeat(np.arange(n), frames).astype(np.int32), frame=np.tile(np.arange(frames), n).astype(np.int32),
        xy=xy, yaw=yaw, train=np.ones(n * frames, bool), recording=np.array(["r"] * (n * frames), dtype=object), spacing=1.0,
    )  # fmt: skip
    build_anchors(scene, NomadConfig(context_size=1, len_traj_pred=4, max_dist_cat=5))
    return scene


def test_retrieval_returns_the_label_of_the_nearest_view_and_goal(bench: ModuleType) -> None:
    scene = _scene()
    train = scene.anchors["train"]  # type: ignore[attr-defined]
    hwc = scene.images.transpose(0, 2, 3, 1)  # type: ignore[attr-defined]
    with_goal = bench.RetrievalSampler(scene, _Identity(), use_goal=True)
    view_only = bench.RetrievalSampler(scene, _Identity(), use_goal=False)
    for a in (0, 5, len(train) - 1):
        row, offset = int(train.rows[a]), int(train.max_offset[a])
        context = hwc[[row - 1, row]][None]
        goal = hwc[row + offset][None]
        np.testing.assert_array_equal(with_goal(context, goal)[0], train.actions[a])
        np.testing.assert_array_equal(view_only(context, goal)[0], train.actions[a])
    # goals are drawn as training draws them: ahead of the anchor, within its trajectory, up to its largest offset
    same_traj = scene.traj[with_goal.goal_rows] == scene.traj[train.rows][:, None]  # type: ignore[attr-defined]
    ahead = with_goal.goal_rows - train.rows[:, None]
    assert same_traj[with_goal.valid].all() and (ahead[with_goal.valid] >= 1).all()
    assert (with_goal.valid.sum(axis=1) == train.max_offset).all()
