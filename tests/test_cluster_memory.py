"""ClusterMemory: assignment at tau, the structure-sensitive rule, centres, uniform replay, state."""

from __future__ import annotations

import math

import numpy as np
import pytest

from continual.cluster_memory import ClusterMemory
from hyperbolic import PoincareBall
from training.sample_records import SAMPLE_DTYPE

# chi-square critical values at p = 0.001 (upper tail), from standard tables
CHI2_999 = {9: 27.877, 19: 43.820, 29: 59.703}


def refs(ids: list[int], scene: int = 0) -> np.ndarray:
    r = np.zeros(len(ids), dtype=SAMPLE_DTYPE)
    r["anchor"] = ids
    r["scene"] = scene
    return r


def test_cluster_creation_at_tau_euclidean() -> None:
    mem = ClusterMemory(max_clusters=3, capacity=4, tau=0.5, geometry="euclidean")
    pts = np.array([[0.0, 0.0], [0.6, 0.0], [0.0, 0.5], [-0.8, 0.0], [0.0, -0.9]])
    out = mem.insert_many(pts, refs([0, 1, 2, 3, 4]), refresh="item")
    # x0 opens cluster 0; x1 is 0.6 > tau from it: cluster 1
    assert (out[0].outcome, out[0].cluster) == ("created", 0)
    assert (out[1].outcome, out[1].cluster) == ("created", 1)
    # x2 is exactly tau from centre 0: "exceeds tau" is strict, so it joins; centre 0 -> (0, 0.25)
    assert (out[2].outcome, out[2].cluster) == ("appended", 0)
    np.testing.assert_allclose(mem.centres[0], [0.0, 0.25])
    # x3: |(-0.8, -0.25)| = 0.838 > tau and only 2 of 3 clusters exist: cluster 2
    assert (out[3].outcome, out[3].cluster) == ("created", 2)
    # x4 is beyond tau of every centre but C = 3 is reached: joins the nearest,
    # distances 1.15 (c0), sqrt(0.36 + 0.81) = 1.082 (c1), sqrt(0.64 + 0.81) = 1.204 (c2)
    assert (out[4].outcome, out[4].cluster) == ("appended", 1)
    np.testing.assert_allclose(mem.centres[1], [0.3, -0.45])
    assert mem.num_clusters == 3 and len(mem) == 5
    assert mem.counts == {"created": 3, "appended": 2, "reclaimed": 0, "replaced": 0, "rejected": 0}


def test_cluster_creation_just_beyond_tau_in_the_ball() -> None:
    tau = 0.25  # binary fractions: the distances below are exact
    mem = ClusterMemory(max_clusters=2, capacity=8, tau=tau, geometry="poincare")
    mem.insert(np.array([0.125, 0.0]), refs([0])[0])
    assert mem.insert(np.array([0.125 + tau, 0.0]), refs([1])[0]).outcome == "appended"  # d_E = tau: joins
    c = mem.centres[0].copy()
    beyond = c + np.array([0.0, tau + 1e-9])
    assert mem.insert(beyond, refs([2])[0]).outcome == "created"
    assert mem.num_clusters == 2


def test_replacement_rule_on_a_hand_built_euclidean_cluster() -> None:
    mem = ClusterMemory(max_clusters=1, capacity=3, tau=100.0, geometry="euclidean")
    mem.insert_many(np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 0.2]]), refs([10, 11, 12]))
    # centre (0, 0.2/3); member distances 1.0022, 1.0022, 0.1333: slot 2 is closest
    np.testing.assert_allclose(mem.centres[0], [0.0, 0.2 / 3])
    np.testing.assert_allclose(mem.centre_dist[0], [math.hypot(1, 0.2 / 3)] * 2 + [0.4 / 3])
    # a point nearer to the centre than the closest member (0.0333 < 0.1333) is rejected
    before = mem.emb.copy()
    assert mem.insert(np.array([0.0, 0.1]), refs([13])[0]).outcome == "rejected"
    np.testing.assert_array_equal(mem.emb, before)
    np.testing.assert_allclose(mem.centres[0], [0.0, 0.2 / 3])
    # a farther point (2.0667 > 0.1333) replaces slot 2; the centre becomes the new mean
    ins = mem.insert(np.array([0.0, -2.0]), refs([14])[0])
    assert (ins.outcome, ins.slot) == ("replaced", 2)
    assert list(mem.refs[0]["anchor"]) == [10, 11, 14]
    np.testing.assert_allclose(mem.centres[0], [0.0, -2.0 / 3])


def test_replacement_rule_uses_the_hyperbolic_distance_to_the_karcher_mean() -> None:
    # (+-0.5, 0) and (0, +-0.3): symmetric under both reflections, so the Karcher mean is the origin
    mem = ClusterMemory(max_clusters=1, capacity=4, tau=100.0, geometry="poincare", karcher_iters=200)
    mem.insert_many(np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.3], [0.0, -0.3]]), refs([0, 1, 2, 3]))
    np.testing.assert_allclose(mem.centres[0], [0.0, 0.0], atol=1e-12)
    # d_H(0, x) = 2 artanh |x|
    np.testing.assert_allclose(mem.centre_dist[0], [2 * math.atanh(0.5)] * 2 + [2 * math.atanh(0.3)] * 2, rtol=1e-12)
    # 2 artanh(0.25) = 0.511 < 2 artanh(0.3) = 0.619: rejected
    assert mem.insert(np.array([0.0, 0.25]), refs([4])[0]).outcome == "rejected"
    # 2 artanh(0.7) = 1.735 > 0.619: replaces the first of the two closest members (slot 2)
    ins = mem.insert(np.array([0.0, 0.7]), refs([5])[0])
    assert (ins.outcome, ins.slot) == ("replaced", 2)
    ball = PoincareBall(1.0)
    members = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.7], [0.0, -0.3]])
    expected = ball.karcher_mean(members).numpy()
    np.testing.assert_allclose(mem.centres[0], expected, atol=1e-10)
    assert expected[1] > 0.05  # the new member pulled the centre up the y axis
    np.testing.assert_allclose(mem.centre_dist[0], ball.dist(members, expected[None]).numpy(), rtol=1e-10)


def test_centres_are_the_karcher_mean_in_the_ball_and_the_mean_in_euclidean_space() -> None:
    """Two points 0 and (0.9, 0): the Karcher mean is the geodesic midpoint, radius artanh(0.9)."""
    members = np.array([[0.0, 0.0], [0.9, 0.0]])
    euc = ClusterMemory(1, 2, 100.0, "euclidean")
    hyp = ClusterMemory(1, 2, 100.0, "poincare", karcher_iters=200)
    euc.insert_many(members, refs([0, 1]))
    hyp.insert_many(members, refs([0, 1]))
    np.testing.assert_allclose(euc.centres[0], [0.45, 0.0])
    # d_H(0, r) = 2 artanh r, so the midpoint of 0 and 0.9 has |x| = tanh(artanh(0.9) / 2) = 0.6268
    np.testing.assert_allclose(hyp.centres[0], [math.tanh(math.atanh(0.9) / 2), 0.0], atol=1e-12)
    np.testing.assert_allclose(hyp.centre_dist[0], [math.atanh(0.9)] * 2, rtol=1e-10)


def test_few_karcher_iterations_are_close_to_converged() -> None:
    """The default 5 Lou iterations from the Euclidean mean, on spread 128-d points near the boundary."""
    rng = np.random.default_rng(0)
    z = rng.normal(size=(128, 128))
    z *= (rng.uniform(0.5, 2.5, size=(128, 1)) / np.linalg.norm(z, axis=1, keepdims=True))
    ball = PoincareBall(1.0)
    x = ball.project(z).numpy()  # radii 1..5, |x| up to tanh(2.5) = 0.987
    few = ball.karcher_mean(x, max_iter=5)
    full = ball.karcher_mean(x)
    f_few, f_full = float(ball.karcher_objective(few, x)), float(ball.karcher_objective(full, x))
    assert f_full * (1 - 1e-12) <= f_few < f_full * (1 + 1e-3)
    assert float(ball.dist(few[None], full[None])[0]) < 0.05


def test_batch_refresh_judges_a_batch_against_the_centres_at_its_start() -> None:
    pts = np.array([[0.0, 0.0], [0.6, 0.0], [0.0, 0.5], [-0.8, 0.0], [0.0, -0.9]])
    mem = ClusterMemory(max_clusters=3, capacity=4, tau=0.5, geometry="euclidean")
    out = mem.insert_many(pts, refs([0, 1, 2, 3, 4]))  # one batch
    # x4 now sees centre 0 still at (0, 0) (distance 0.9 < 1.08 to centre 1), so it joins cluster 0
    assert [o.cluster for o in out] == [0, 1, 0, 2, 0]
    # after the batch every changed centre is the mean of its members, and the cache matches
    np.testing.assert_allclose(mem.centres[0], pts[[0, 2, 4]].mean(0))
    np.testing.assert_allclose(mem.centre_dist[0, :3], np.linalg.norm(pts[[0, 2, 4]] - mem.centres[0], axis=1))
    # with one item per cluster in a batch, batch and item refresh agree exactly
    a = ClusterMemory(3, 4, 0.5, "poincare", karcher_iters=5)
    b = ClusterMemory(3, 4, 0.5, "poincare", karcher_iters=5)
    rng = np.random.default_rng(0)
    seeds = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5]])
    a.insert_many(seeds, refs([0, 1, 2]))
    b.insert_many(seeds, refs([0, 1, 2]), refresh="item")
    for step in range(6):
        batch = seeds + rng.normal(scale=0.05, size=seeds.shape)
        oa = a.insert_many(batch, refs([3 * step + 3 + i for i in range(3)]))
        ob = b.insert_many(batch, refs([3 * step + 3 + i for i in range(3)]), refresh="item")
        assert oa == ob
    np.testing.assert_allclose(a.centres, b.centres, rtol=0, atol=1e-15)


def test_replay_samples_uniformly_from_the_union_of_clusters() -> None:
    # 20 items in clusters of very different sizes: 12, 5, 2, 1
    mem = ClusterMemory(max_clusters=4, capacity=12, tau=0.5, geometry="euclidean")
    pts, ids = [], []
    for k, size in enumerate([12, 5, 2, 1]):
        for j in range(size):
            pts.append([10.0 * k, 0.0])
            ids.append(len(ids))
    mem.insert_many(np.array(pts), refs(ids))
    assert list(mem.sizes) == [12, 5, 2, 1]
    rng = np.random.default_rng(0)
    draws, n = 4000, 5
    counts = np.zeros(20)
    for _ in range(draws):
        pick = mem.sample(n, rng)["anchor"]
        assert len(set(pick.tolist())) == n  # without replacement
        counts[pick] += 1
    expected = draws * n / 20
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < CHI2_999[19], (chi2, counts)
    # a per-cluster-uniform sampler would give the single-item cluster 1/4 of the draws instead of 1/20
    assert counts[19] / (draws * n) < 0.08


def test_sample_more_than_stored_returns_everything_once() -> None:
    mem = ClusterMemory(2, 4, 0.1, "euclidean")
    mem.insert_many(np.array([[0.0], [1.0], [2.0]]), refs([7, 8, 9]))
    got = mem.sample(10, np.random.default_rng(1))
    assert sorted(got["anchor"].tolist()) == [7, 8, 9]


def test_state_round_trip_preserves_structure_and_draws() -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(60, 8)) * 0.1
    mem = ClusterMemory(4, 10, 0.25, "poincare", karcher_iters=5)
    mem.insert_many(pts, refs(list(range(60))))
    other = ClusterMemory(4, 10, 0.25, "poincare", karcher_iters=5)
    other.load_state_dict(mem.state_dict())
    assert other.summary() == mem.summary()
    a = mem.sample(7, np.random.default_rng(5))
    b = other.sample(7, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    # both continue identically
    x = rng.normal(size=8) * 0.1
    assert mem.insert(x, refs([99])[0]) == other.insert(x, refs([99])[0])
    np.testing.assert_array_equal(mem.centres, other.centres)


def test_points_outside_the_ball_are_refused() -> None:
    mem = ClusterMemory(2, 2, 0.1, "poincare", curvature=4.0)
    with pytest.raises(ValueError, match="outside the Poincare ball"):
        mem.insert(np.array([0.5, 0.0]), refs([0])[0])  # c|x|^2 = 1
    mem.insert(np.array([0.49, 0.0]), refs([0])[0])


def test_summary_names_scenes_and_centre_norms() -> None:
    mem = ClusterMemory(3, 4, 0.2, "poincare")
    mem.insert_many(np.array([[0.1, 0.0], [0.12, 0.0]]), refs([0, 1], scene=0))
    mem.insert_many(np.array([[-0.5, 0.0]]), refs([2], scene=1))
    s = mem.summary(["A", "B"])
    assert [c["scenes"] for c in s["clusters"]] == [{"A": 2}, {"B": 1}]
    assert s["clusters"][1]["centre_norm"] == pytest.approx(0.5)
    assert s["clusters"][1]["centre_radius"] == pytest.approx(2 * math.atanh(0.5))


def _stream(mem: ClusterMemory, pts: np.ndarray, start: int = 0, scene: int = 0) -> list:
    return mem.insert_many(pts, refs(list(range(start, start + len(pts))), scene=scene))


def test_few_clusters_fill_the_whole_budget() -> None:
    """Two clusters of C = 4 open: they take all B = 8 slots instead of 2 x M = 4."""
    mem = ClusterMemory(max_clusters=4, capacity=2, tau=1.0, geometry="euclidean")
    pts = np.array([[0.0, 0.0], [10.0, 0.0]] * 6) + np.linspace(0, 0.1, 12)[:, None]
    for i, p in enumerate(pts):
        mem.insert(p, refs([i])[0])
        assert len(mem) == min(i + 1, mem.budget) == min(mem.offered, 8)
    assert mem.num_clusters == 2 and list(mem.sizes[:2]) == [4, 4]
    assert mem.counts["rejected"] + mem.counts["replaced"] == 4  # the paper's rule at F = 8 // 2 = 4


def test_a_new_cluster_when_full_takes_a_slot_from_the_fullest() -> None:
    mem = ClusterMemory(max_clusters=3, capacity=2, tau=1.0, geometry="euclidean")  # B = 6
    # cluster 0 gets 4 items, cluster 1 gets 2: full
    _stream(mem, np.array([[0.0, 0.0], [0.0, 0.1], [0.0, -0.1], [0.0, 0.3], [10.0, 0.0], [10.0, 0.2]]))
    assert list(mem.sizes[:2]) == [4, 2] and len(mem) == 6
    # centre 0 = (0, 0.075): the closest member is (0, 0.1) (0.025 away), which leaves
    ins = mem.insert(np.array([-10.0, 0.0]), refs([99])[0])
    assert ins.outcome == "created" and list(mem.sizes) == [3, 2, 1] and len(mem) == 6
    assert sorted(mem.refs[0, :3]["anchor"].tolist()) == [0, 2, 3]
    np.testing.assert_allclose(mem.centres[0], [0.0, 0.2 / 3])
    # F = 6 // 3 = 2: cluster 2 (1 item) is below it, so its next candidate reclaims a slot from cluster 0
    ins = mem.insert(np.array([-10.0, 0.1]), refs([100])[0])
    assert ins.outcome == "reclaimed" and list(mem.sizes) == [2, 2, 2]
    # now every cluster is at F = M = 2: the paper's rule (a point nearer the centre than every member is rejected)
    assert mem.insert(np.array([-10.0, 0.05]), refs([101])[0]).outcome == "rejected"
    assert mem.counts == {"created": 3, "appended": 4, "reclaimed": 1, "replaced": 0, "rejected": 1}


@pytest.mark.parametrize("geometry", ["euclidean", "poincare"])
def test_occupancy_is_min_offered_budget_for_uneven_streams(geometry: str) -> None:
    """Random streams with very uneven clusters, item and batch refresh: never a slot left unused."""
    rng = np.random.default_rng(7)
    for refresh in ("item", "batch"):
        mem = ClusterMemory(max_clusters=5, capacity=6, tau=0.3, geometry=geometry, budget=32)
        centres = rng.uniform(-0.6, 0.6, size=(7, 3)) / 2
        weights = np.array([0.6, 0.2, 0.1, 0.05, 0.03, 0.01, 0.01])
        for step in range(12):
            which = rng.choice(7, size=8, p=weights)
            pts = centres[which] + rng.normal(scale=0.02, size=(8, 3))
            _stream(mem, pts, start=8 * step) if refresh == "batch" else [
                mem.insert(p, refs([8 * step + i])[0]) for i, p in enumerate(pts)
            ]
            assert len(mem) == min(mem.offered, 32)
            assert mem.sizes[: mem.num_clusters].min() >= 1
            # every stored reference is one that was offered, none twice
            anchors = mem.stored()[0]["anchor"]
            assert len(set(anchors.tolist())) == len(anchors)
        # clusters below the fair quota hold everything they were offered that fits
        assert mem.sizes.sum() == 32


def _lou_reference(x: np.ndarray, iters: int) -> np.ndarray:
    """Lou et al.'s Frechet-mean iteration from the Euclidean mean, written out directly (unit ball)."""
    p_sq = (x**2).sum(-1)
    mu = x.mean(0)
    for _ in range(iters):
        y = ((x - mu) ** 2).sum(-1) / ((1 - p_sq) * (1 - mu @ mu))
        g = np.where(y > 1e-12, 2 * np.arccosh(1 + 2 * y) / np.sqrt(np.maximum(y * y + y, 1e-300)), 4 - 8 * y / 3)
        alpha = g / (1 - p_sq)
        b, s = alpha @ x, alpha.sum() + alpha @ p_sq
        mu = 2 * b / (s + math.sqrt(max(s * s - 4 * (b @ b), 0.0)))
    return mu


def test_batched_centre_refresh_agrees_with_each_clusters_own_karcher_mean() -> None:
    """A demo-shaped stream (128-d ball points, C = 10, 1280 items, batches of 32): after every batch, each
    centre is its members' 5-iteration Karcher mean to 1e-6, though all changed clusters iterate in one call."""
    rng = np.random.default_rng(3)
    ball = PoincareBall(1.0)
    directions = rng.normal(size=(14, 128))
    z = directions[rng.integers(0, 14, size=1400)] * rng.uniform(0.05, 0.2, size=(1400, 1)) + rng.normal(scale=0.03, size=(1400, 128))
    x = ball.project(z).numpy()
    mem = ClusterMemory(10, 128, 0.7, "poincare", karcher_iters=5)
    worst = 0.0
    for start in range(0, len(x), 32):
        changed = {o.cluster for o in mem.insert_many(x[start : start + 32], refs(list(range(start, start + 32)))) if o.outcome != "rejected"}
        for k in changed:
            members = mem.emb[k, : mem.sizes[k]]
            expected = members[0] if len(members) == 1 else _lou_reference(members, 5)
            worst = max(worst, float(np.abs(mem.centres[k] - expected).max()))
            np.testing.assert_allclose(mem.centre_dist[k, : len(members)], ball.dist_array(members, mem.centres[k][None]), rtol=0, atol=0)
    assert mem.num_clusters == 10 and len(mem) == 1280 and mem.counts["replaced"] > 0
    assert worst <= 1e-6, worst


def _reference_insert_many(mem: ClusterMemory, xs: np.ndarray, rs: np.ndarray) -> list:
    """insert_many's batch mode as it was: the per-item rule with the refresh deferred, then one refresh."""
    out = [mem.insert(x, r, defer_refresh=True) for x, r in zip(xs, rs)]
    mem.refresh_pending()
    return out


def _ball_stream(rng: np.random.Generator, n: int, dim: int, modes: int, spread: float, geometry: str) -> np.ndarray:
    """Points around a few modes, some repeated exactly (argmin and comparison ties), inside the ball."""
    centres = rng.normal(size=(modes, dim)) * (0.5 / math.sqrt(dim))
    pts = centres[rng.integers(0, modes, size=n)] + rng.normal(scale=spread / math.sqrt(dim), size=(n, dim))
    repeat = rng.random(n) < 0.1
    pts[repeat] = pts[rng.integers(0, n, size=int(repeat.sum()))]
    if geometry == "poincare":
        norm = np.linalg.norm(pts, axis=1, keepdims=True)
        pts = np.where(norm > 0.9, pts * (0.9 / np.maximum(norm, 1e-300)), pts)
    return pts


@pytest.mark.parametrize("geometry", ["poincare", "euclidean"])
@pytest.mark.parametrize(
    ("seed", "clusters", "capacity", "budget", "tau", "dim", "batch"),
    [
        (0, 10, 8, None, 0.3, 16, 32),  # many creations, then full clusters: replacement and rejection
        (1, 4, 6, 30, 0.05, 8, 17),  # tau small: C reached at once, budget != C x M
        (2, 6, 5, 13, 5.0, 4, 9),  # tau large: one cluster holds everything until the budget is used up
        (3, 5, 40, 37, 0.45, 128, 48),  # the trainer's shape of batch, 128-d, reclaiming as clusters open late
        (4, 3, 2, 5, 0.2, 2, 1),  # batches of one
    ],
)
def test_batch_insert_makes_the_per_item_loops_decisions_exactly(
    geometry: str, seed: int, clusters: int, capacity: int, budget: int | None, tau: float, dim: int, batch: int
) -> None:
    rng = np.random.default_rng(seed)
    fast = ClusterMemory(clusters, capacity, tau, geometry, curvature=1.0 if seed % 2 else 2.0, budget=budget)
    ref = ClusterMemory(clusters, capacity, tau, geometry, curvature=1.0 if seed % 2 else 2.0, budget=budget)
    # modes appear over time, as scenes do: clusters open late and reclaim slots
    pts = np.concatenate([_ball_stream(rng, 120, dim, m, 0.3, geometry) for m in (2, 4, 8)]) / (1.0 if seed % 2 else math.sqrt(2.0))
    seen: dict[str, int] = {}
    start = 0
    while start < len(pts):
        size = int(rng.integers(1, 2 * batch + 1)) if batch > 1 else 1
        sl = slice(start, start + size)
        rs = refs(list(range(start, start + len(pts[sl]))), scene=start % 3)
        got, want = fast.insert_many(pts[sl], rs), _reference_insert_many(ref, pts[sl], rs)
        assert got == want, start
        for o in got:
            seen[o.outcome] = seen.get(o.outcome, 0) + 1
        start += size
    assert fast.counts == ref.counts and fast.offered == ref.offered and fast.num_clusters == ref.num_clusters
    np.testing.assert_array_equal(fast.sizes, ref.sizes)
    np.testing.assert_array_equal(fast.refs, ref.refs)  # every slot, the vacated ones too
    np.testing.assert_array_equal(fast.emb, ref.emb)
    np.testing.assert_array_equal(fast.centre_dist, ref.centre_dist)
    np.testing.assert_allclose(fast.centres, ref.centres, rtol=0, atol=1e-12)
    assert seen.get("created", 0) >= (1 if tau > 1 else min(clusters, 2)) and seen.get("appended", 0) > 0
    assert seen.get("replaced", 0) > 0 and seen.get("rejected", 0) > 0
    if seed in (0, 1, 3):
        assert seen.get("reclaimed", 0) > 0


def test_batch_insert_refuses_a_bad_row_before_inserting_any() -> None:
    mem = ClusterMemory(2, 2, 0.1, "poincare", curvature=4.0)
    with pytest.raises(ValueError, match="outside the Poincare ball"):
        mem.insert_many(np.array([[0.1, 0.0], [0.5, 0.0]]), refs([0, 1]))  # c|x|^2 = 1 in row 1
    assert len(mem) == 0 and mem.offered == 0
    with pytest.raises(ValueError, match="3 values"):
        mem.insert_many(np.zeros((2, 3)), refs([0, 1]))


@pytest.mark.parametrize("geometry", ["poincare", "euclidean"])
def test_a_memory_that_lumps_several_scenes_into_one_cluster_is_flagged(geometry: str) -> None:
    """What `train` and `memory show` print when tau is too large for the embeddings (or all graphs are empty)."""
    from training.memory_view import one_cluster_warning, render_memory

    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 0.05, (20, 4)), rng.normal(0, 0.05, (20, 4)) + np.array([0.3, 0, 0, 0])

    def memory(tau: float) -> ClusterMemory:
        mem = ClusterMemory(max_clusters=4, capacity=16, tau=tau, geometry=geometry)  # type: ignore[arg-type]
        mem.insert_many(a, refs(list(range(20)), scene=0))
        mem.insert_many(b, refs(list(range(20)), scene=1))
        return mem

    lumped = memory(tau=10.0)
    summary = {"method": "euc", "stage": 2, "stage_scene": "B", "stage_done": True, "epoch": 0, **lumped.summary(["A", "B"])}
    assert len(summary["clusters"]) == 1 and summary["clusters"][0]["scenes"] == {"A": 20, "B": 20}
    warning = one_cluster_warning(summary, "euc")
    assert warning is not None and "all 40 items of 2 scenes in one cluster" in warning and "tau = 10.0" in warning
    assert "method.tau_euc" in warning and warning in render_memory(summary, "euc-0123", "last.pt")

    # apart: several clusters; one scene in one cluster; a memory of one allowed cluster says nothing
    apart = memory(tau=0.2)
    assert len(apart.summary()["clusters"]) > 1
    assert one_cluster_warning({**apart.summary(["A", "B"])}, "euc") is None
    single = ClusterMemory(max_clusters=4, capacity=16, tau=10.0, geometry=geometry)  # type: ignore[arg-type]
    single.insert_many(a, refs(list(range(20)), scene=0))
    assert one_cluster_warning(single.summary(["A"]), "euc") is None
    one_allowed = ClusterMemory(max_clusters=1, capacity=64, tau=10.0, geometry=geometry)  # type: ignore[arg-type]
    one_allowed.insert_many(np.concatenate([a, b]), np.concatenate([refs(list(range(20)), 0), refs(list(range(20)), 1)]))
    assert one_cluster_warning(one_allowed.summary(["A", "B"]), "euc") is None
