"""A stored run is reused when its id matches, so what a seed draws must not change under the same id.

The run id hashes the run's inputs and settings and ``TRAINER_VERSION``, not
the code that turns a seed into samples, goal masks, view shifts and replay
draws (``training/samples.py``, the trainer's per-epoch streams, the
methods' buffers). A change there would give other runs under the ids of
stored ones, which `train` and the study then read back as if this code had
trained them. This test pins those draws: a short run's step trace
(``HYPERDCM_TRAIN_TRACE``: every step's samples, goal masks, view shifts and
replayed samples) over fixed synthetic recordings, digested, against the
digest recorded for the current ``TRAINER_VERSION``. The draws are integers
from NumPy's generators, so the digest is the same on every machine.

When it fails because the draws changed on purpose: bump ``TRAINER_VERSION``
(training/run_dir.py), which gives every run a new id, and record the new
digest under it. When the inputs changed (the fixture recordings, decode),
record the new digest under the same version: those changes reach the run
id already, through the input keys.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from tests.conftest import TINY_POLICY, decoded_project, run_cli
from training.run_dir import TRAINER_VERSION

#: TRAINER_VERSION -> the digest of the trace below
TRACE_DIGESTS = {"2": "e36e46616475ea6e902a53bca20fe3a23be0c8be396637fcac1f349225967c1b"}


@pytest.fixture(scope="module")
def trace(tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    project = decoded_project(tmp_path_factory.mktemp("identity"), ("A", "B"), first_move_s=20.0, last_move_s=15.0)
    out = tmp_path_factory.mktemp("trace")
    args = ["train", "--method", "tiny-er", "--scenes", "A,B", "--epochs-per-scene", "2", "--seed", "3", "--set", "train.eval_cases=4"]
    for s in [*TINY_POLICY, "policy.yaw_augment_px=2", "policy.goal_mask_prob=0.5"]:
        args += ["--set", s]
    run_cli(args, project, check=True, HYPERDCM_TRAIN_TRACE=str(out))
    return [json.loads(line) for line in (out / "rank-0.jsonl").read_text().splitlines()]


def test_a_seed_draws_what_it_drew_under_this_trainer_version(trace: list[dict]) -> None:
    # the trace covers every stream: both stages and epochs, replay after the first step, masks and shifts
    assert {(t["stage"], t["epoch"]) for t in trace} == {(0, 0), (0, 1), (1, 0), (1, 1)}
    assert any(t["replay"] for t in trace) and all(t["shifts"] is not None for t in trace)
    assert any(any(t["goal_mask"]) for t in trace) and any(not all(t["goal_mask"]) for t in trace)
    digest = hashlib.sha256(json.dumps(trace, sort_keys=True).encode()).hexdigest()
    assert digest == TRACE_DIGESTS.get(TRAINER_VERSION), (
        f"a seed now draws other samples, goal masks, view shifts or replay than runs stored under TRAINER_VERSION "
        f"{TRAINER_VERSION} did (trace digest {digest}): if the draws changed on purpose, bump TRAINER_VERSION in "
        f"training/run_dir.py and record the digest under it in TRACE_DIGESTS; if only this test's inputs changed, "
        f"record it under the current version (see the module docstring)"
    )


#: TRAINER_VERSION -> geometry -> the digest of :func:`memory_decisions`
MEMORY_DIGESTS: dict[str, dict[str, str]] = {
    "2": {
        "poincare": "8a103b4064967333b37be9c74f6b2033af42f90b8a1431512f3bbf9fb9866cf5",
        "euclidean": "69e7a1d0aaffe9d9fdca6be56aad8e11c42031180816be12415cba370207393a",
    }
}


def memory_decisions(geometry: str) -> list:  # type: ignore[type-arg]
    """Every insertion's (outcome, cluster, slot) and every replay draw of a cluster memory fed a fixed stream.

    The replay memory of `hyp` and `euc` is not drawn from the seed alone: which samples it keeps and
    replays follows its assignment, quota, replacement and centre refresh. A change there gives stored
    runs of those methods other results under their ids, as a changed sample draw does for every method
    (the trace above, of a `tiny-er` run, never reaches this code). The stream has what real embeddings
    have: clusters of several sizes that open one after another, exact duplicates (frames with one scene
    graph, empty graphs at the origin), a budget that fills and then replaces and reclaims. Only integers
    are pinned, and no two distinct points are near a tie, so the digest is the same on every machine.
    """
    import numpy as np

    from continual.cluster_memory import ClusterMemory
    from training.sample_records import SAMPLE_DTYPE

    rng = np.random.default_rng(20261225)
    dim = 8
    centres = rng.normal(0.0, 0.25, (6, dim))
    centres *= (0.6 / np.linalg.norm(centres, axis=1).clip(0.6))[:, None]  # inside the ball, apart
    mem = ClusterMemory(max_clusters=4, capacity=12, tau=0.35, geometry=geometry)  # type: ignore[arg-type]
    out: list = []  # type: ignore[type-arg]
    anchor = 0
    for batch in range(24):
        # scenes visit clusters in turn, as a continual stream does; a third of each batch repeats a point
        k = rng.integers(0, min(6, 2 + batch // 4), 16)
        xs = centres[k] + rng.normal(0.0, 0.04, (16, dim))
        xs[::3] = xs[0] if batch % 2 else 0.0  # duplicates: one graph seen again, or empty graphs at z = 0
        r = np.zeros(16, dtype=SAMPLE_DTYPE)
        r["anchor"] = np.arange(anchor, anchor + 16)
        r["scene"] = batch // 5
        anchor += 16
        out += [(i.outcome, i.cluster, i.slot) for i in mem.insert_many(xs, r)]
        out.append(sorted(mem.sample(8, np.random.default_rng(batch))["anchor"].tolist()))
    assert mem.counts["replaced"] and mem.counts["reclaimed"] and mem.counts["rejected"] and mem.num_clusters == 4
    return out


@pytest.mark.parametrize("geometry", ["poincare", "euclidean"])
def test_the_cluster_memory_decides_what_it_decided_under_this_trainer_version(geometry: str) -> None:
    digest = hashlib.sha256(json.dumps(memory_decisions(geometry)).encode()).hexdigest()
    assert digest == MEMORY_DIGESTS.get(TRAINER_VERSION, {}).get(geometry), (
        f"the {geometry} cluster memory now keeps or replays other samples than runs stored under TRAINER_VERSION "
        f"{TRAINER_VERSION} did (digest {digest}): if its decisions changed on purpose, bump TRAINER_VERSION in "
        "training/run_dir.py and record the digests under it in MEMORY_DIGESTS"
    )
