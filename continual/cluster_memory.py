"""The HyperDCM paper's dynamic cluster memory (its memory scheduling, update and replay), with an exact total budget.

At most ``max_clusters`` (C) clusters sharing a total ``budget`` of B items
(default C x M, M = ``capacity``, the paper's per-cluster capacity); an item is
a sample reference plus its embedding (no pixels). For each new embedding x:

1. **Assignment** (Euclidean, for speed, in both geometries): d_E to every
   centre; if the smallest exceeds ``tau`` and fewer than C clusters exist, x
   opens a new cluster (its centre is x); otherwise it joins the nearest.
2. **Insertion**, the budget shared by quota:

   - While fewer than B items are stored, x is always kept (appended to its
     cluster, or as the first member of a new one). A cluster may then hold
     more than M: the quota of clusters not yet opened is not left empty.
   - Once B items are stored, each of the n open clusters has the fair quota
     F = B // n (F = M when all C clusters exist and B = C x M).

     * x opens a new cluster, or joins a cluster holding fewer than F items:
       x takes a slot from the *fullest* cluster (lowest index among ties),
       which gives up its member closest to its centre (the member the
       paper's rule would replace first). Outcome "reclaimed" (or "created").
     * x joins a cluster holding F or more items: the paper's
       structure-sensitive rule with the *structural* distance d_S (d_H in the
       ball for ``poincare``, L2 for ``euclidean``): let x_j be the member
       closest to the centre; if d_S(x, centre) > d_S(x_j, centre), x replaces
       x_j (it is "structurally richer"), else x is rejected.

   So the memory holds exactly min(items offered, B) after every insertion,
   quota left unused by clusters with few candidates stays with the clusters
   that have more, and clusters above their quota shrink toward it, fullest
   first, as other clusters receive candidates. When all C clusters are open
   and full at M, no cluster is below its quota and the rule is the paper's.
   Every choice is deterministic (no random numbers).
3. **Centre refresh**, only in the clusters that changed (after each item, or
   once per mini-batch for the clusters the batch changed; see
   :meth:`ClusterMemory.insert_many`): the Karcher mean
   argmin_y sum d_H(y, x_i)^2 by Lou et al.'s fixed-point iteration
   (:meth:`hyperbolic.PoincareBall.karcher_mean`, float64) with a small fixed
   number of iterations (``karcher_iters``; the paper: "a small fixed number
   of Riemannian gradient steps within the affected cluster"), or the
   arithmetic mean for ``euclidean``. A rejected x changes nothing. The
   clusters a batch changed iterate together, in one
   :meth:`hyperbolic.PoincareBall.karcher_means_array` call. Other starts
   do not pay (``benchmarks/bench_karcher_starts.py``, scene A's stream, 138
   refreshes): Lou's iteration gains about a digit per step whatever the
   start, and a batch moves a centre by a median 1e-2 (up to 0.4), so from
   the previous centre 5 iterations end at most 3e-4 from the converged mean
   against 7e-6 from the Euclidean mean (medians 3e-8 and 5e-8), and even 7
   leave 2e-5; the Einstein midpoint starts 15x closer than the Euclidean
   mean but after 5 iterations is no closer (at most 1.6e-5). Those figures
   are scene A's; on other data 5 iterations end farther from the converged
   mean (up to 1.9e-4 on synthetic 5-d clusters of 10 points at c = 1, 1.4e-3
   at c = 2), which moves only decisions at near-ties.

Replay draws n items uniformly without replacement from the union of all
clusters. Everything is float64 NumPy except the two hyperbolic calls,
which go through :class:`hyperbolic.PoincareBall`'s NumPy entry points.

Every member's d_S to its centre is cached and recomputed with the centre,
so the rule costs one distance per insertion; the refresh is the only
O(M * D * iterations) part. In batch mode (the trainer's) the centres do not
move within a batch except where a new cluster opens, so
:meth:`ClusterMemory.insert_many` measures the whole batch at once: d_E of
every item to every centre and d_S of every item to its nearest centre in
one call each, one more column per cluster opened mid-batch, then the rule
item by item on plain Python ints. The distances are the per-item
expressions reduced along the same axis, so the decisions, slots and values
are those of the per-item :meth:`ClusterMemory.insert`, bit for bit (checked
on random streams in tests/test_cluster_memory.py). On the demo
(``benchmarks/bench_train.py``: 32 items a step, 128-d, C = 10, three
clusters open) a batch then costs about 0.25 ms of decisions and 0.6 ms of
centre refresh (2.5 ms in all when each item was measured on its own), with
the replay draw about 1 % of a ~90 ms training step; a batch into a full
memory whose ten clusters all change costs about 2 ms (3.7 ms before), most
of it the ten Karcher means. Each cluster has room for all B items (a
cluster's members are kept contiguous in its row); checkpoints store only
the occupied slots.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from training.sample_records import SAMPLE_DTYPE, samples_from_state, samples_to_state

Geometry = Literal["poincare", "euclidean"]
Refresh = Literal["item", "batch"]
Outcome = Literal["created", "appended", "reclaimed", "replaced", "rejected"]


@dataclass(frozen=True)
class Insertion:
    outcome: Outcome
    cluster: int
    slot: int | None  # the slot written (None when rejected)


class ClusterMemory:
    """Up to C clusters sharing B slots of (sample reference, embedding); references are SAMPLE_DTYPE records."""

    def __init__(
        self,
        max_clusters: int,
        capacity: int,
        tau: float,
        geometry: Geometry = "poincare",
        curvature: float = 1.0,
        karcher_iters: int = 5,
        budget: int | None = None,
    ) -> None:
        if max_clusters < 1 or capacity < 1:
            raise ValueError("max_clusters and capacity must be >= 1")
        budget = max_clusters * capacity if budget is None else int(budget)
        if budget < max_clusters:
            raise ValueError(f"budget {budget} is below max_clusters {max_clusters}: every cluster needs a slot")
        if geometry not in ("poincare", "euclidean"):
            raise ValueError(f"geometry must be 'poincare' or 'euclidean', got {geometry!r}")
        if tau < 0 or karcher_iters < 1:
            raise ValueError("tau must be >= 0 and karcher_iters >= 1")
        self.max_clusters = max_clusters
        self.capacity = capacity  # M, the paper's per-cluster capacity
        self.budget = budget  # B, the items all clusters share
        self.offered = 0
        self.tau = float(tau)
        self.geometry: Geometry = geometry
        self.curvature = float(curvature)
        self.karcher_iters = karcher_iters
        self.dim: int | None = None
        self.num_clusters = 0
        self.sizes = np.zeros(max_clusters, dtype=np.int64)
        self.refs = np.zeros((max_clusters, budget), dtype=SAMPLE_DTYPE)
        self.emb = np.zeros((max_clusters, budget, 0))
        self.centres = np.zeros((max_clusters, 0))
        self.centre_dist = np.zeros((max_clusters, budget))
        self.counts = {"created": 0, "appended": 0, "reclaimed": 0, "replaced": 0, "rejected": 0}
        self._pending: set[int] = set()
        self._ball: Any = None
        if geometry == "poincare":
            from hyperbolic import PoincareBall

            self._ball = PoincareBall(curvature)

    # ---- geometry ----------------------------------------------------------------
    def structural_distance(self, points: np.ndarray, centre: np.ndarray) -> np.ndarray:
        """d_S of each row of ``points`` (N, D) to ``centre`` (D,), or to the matching row of ``centre`` (N, D): d_H in the ball, else L2."""
        centre = centre.reshape(-1, points.shape[1])
        if self._ball is not None:
            return self._ball.dist_array(points, centre)
        return np.linalg.norm(points - centre, axis=-1)

    def centre_of(self, points: np.ndarray) -> np.ndarray:
        """Karcher mean (poincare, ``karcher_iters`` Lou iterations) or arithmetic mean (euclidean)."""
        return self.centres_of(points, np.array([len(points)]))[0]

    def centres_of(self, points: np.ndarray, sizes: np.ndarray) -> np.ndarray:
        """:meth:`centre_of` of each group of consecutive rows of ``points``, ``sizes`` (G,) rows each."""
        starts = np.cumsum(sizes) - sizes
        if self._ball is None:
            return np.stack([points[a : a + n].mean(axis=0) for a, n in zip(starts, sizes)])
        out = points[starts].copy()  # a lone member is its own centre, exactly
        several = np.flatnonzero(sizes > 1)
        if len(several) == len(sizes):
            out = self._ball.karcher_means_array(points, sizes, max_iter=self.karcher_iters)[0]
        elif len(several):
            rows = np.concatenate([np.arange(starts[g], starts[g] + sizes[g]) for g in several])
            out[several] = self._ball.karcher_means_array(points[rows], sizes[several], max_iter=self.karcher_iters)[0]
        return out

    # ---- insertion -------------------------------------------------------------------
    def _allocate(self, dim: int) -> None:
        self.dim = dim
        self.emb = np.zeros((self.max_clusters, self.budget, dim))
        self.centres = np.zeros((self.max_clusters, dim))

    def _check(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if self.dim is None:
            self._allocate(x.shape[0])
        if x.shape[0] != self.dim:
            raise ValueError(f"embedding has {x.shape[0]} values, the memory holds {self.dim}-d points")
        if self._ball is not None and self.curvature * float(x @ x) >= 1.0:
            raise ValueError("embedding lies on or outside the Poincare ball; project it first")
        return x

    def _refresh(self, clusters: list[int]) -> None:
        """New centres and cached distances of ``clusters``, all in one call (see :meth:`centres_of`)."""
        sizes = self.sizes[clusters]
        members = np.concatenate([self.emb[k, :n] for k, n in zip(clusters, sizes)])
        centres = self.centres_of(members, sizes)
        self.centres[clusters] = centres
        if self._ball is not None:
            dist = self._ball.dist_array_grouped(members, centres, sizes)  # == structural_distance(members, np.repeat(centres, ...))
        else:
            dist = self.structural_distance(members, np.repeat(centres, sizes, axis=0))
        for k, n, start in zip(clusters, sizes, np.cumsum(sizes) - sizes):
            self.centre_dist[k, :n] = dist[start : start + n]

    def nearest(self, x: np.ndarray) -> tuple[int, float]:
        """(index, Euclidean distance) of the nearest centre; (-1, inf) with no clusters."""
        if self.num_clusters == 0:
            return -1, float("inf")
        d = np.linalg.norm(self.centres[: self.num_clusters] - x[None, :], axis=1)
        k = int(np.argmin(d))
        return k, float(d[k])

    def fair_quota(self, clusters: int | None = None) -> int:
        """F = B // n for ``clusters`` (default: the open ones) once the budget is used up."""
        n = self.num_clusters if clusters is None else clusters
        return self.budget // max(n, 1)

    def _changed(self, k: int, defer_refresh: bool) -> None:
        if defer_refresh:
            self._pending.add(k)
        else:
            self._refresh([k])

    def _give_up_slot(self, defer_refresh: bool) -> None:
        """The fullest cluster drops its member closest to its centre (its last member fills the hole)."""
        d = int(np.argmax(self.sizes[: self.num_clusters]))
        n = int(self.sizes[d])
        j = int(np.argmin(self.centre_dist[d, :n]))
        last = n - 1
        self.emb[d, j] = self.emb[d, last]
        self.refs[d, j] = self.refs[d, last]
        self.centre_dist[d, j] = self.centre_dist[d, last]
        self.sizes[d] = last
        self._changed(d, defer_refresh)

    def insert(self, x: np.ndarray, ref: Any, defer_refresh: bool = False) -> Insertion:
        """Assign, insert or reject ``x`` (see the module docstring).

        ``defer_refresh``: leave the changed clusters' centres for :meth:`refresh_pending`
        (used by :meth:`insert_many`); the new member's cached distance is then
        measured to the centre as it stands.
        """
        x = self._check(x)
        self.offered += 1
        full = len(self) >= self.budget
        k, d = self.nearest(x)
        if k < 0 or (d > self.tau and self.num_clusters < self.max_clusters):
            if full:
                self._give_up_slot(defer_refresh)
            k = self.num_clusters
            self.num_clusters += 1
            self.emb[k, 0] = x
            self.refs[k, 0] = ref
            self.sizes[k] = 1
            self.centres[k] = x
            self.centre_dist[k, 0] = 0.0
            self.counts["created"] += 1
            return Insertion("created", k, 0)
        n = int(self.sizes[k])
        outcome: Outcome
        if not full or n < self.fair_quota():
            if full:
                self._give_up_slot(defer_refresh)  # never cluster k: it is below F, the fullest is above
            slot, outcome = n, "appended" if not full else "reclaimed"
            self.sizes[k] = n + 1
            d_new = float(self.structural_distance(x[None, :], self.centres[k])[0]) if defer_refresh else 0.0
        else:
            j = int(np.argmin(self.centre_dist[k, :n]))
            d_new = float(self.structural_distance(x[None, :], self.centres[k])[0])
            if not d_new > self.centre_dist[k, j]:
                self.counts["rejected"] += 1
                return Insertion("rejected", k, None)
            slot, outcome = j, "replaced"
        self.emb[k, slot] = x
        self.refs[k, slot] = ref
        self.counts[outcome] += 1
        if defer_refresh:
            self.centre_dist[k, slot] = d_new
        self._changed(k, defer_refresh)
        return Insertion(outcome, k, slot)

    def refresh_pending(self) -> None:
        """Recompute the centres (and cached distances) of clusters changed since the last refresh."""
        if self._pending:
            self._refresh(sorted(self._pending))
        self._pending.clear()

    def insert_many(self, xs: np.ndarray, refs: np.ndarray, refresh: Refresh = "batch") -> list[Insertion]:
        """Insert rows of ``xs`` with ``refs`` in order.

        ``refresh="item"`` recomputes a cluster's centre after every change, the
        rule read literally. ``"batch"`` (the trainer's default) recomputes each
        changed cluster once, after the whole batch: items of the same batch are
        assigned and judged against the centres as they stood at the batch's
        start (new clusters excepted), which changes a decision only when two
        items of one mini-batch fall into the same cluster, and costs at most C
        Karcher means per step instead of one per item (see benchmarks/bench_train.py).
        Its decisions are those of ``insert(x, r, defer_refresh=True)`` item by item,
        measured for the whole batch at once (:meth:`_insert_batch`); a row that
        :meth:`insert` would refuse makes it raise before any row is inserted.
        """
        if refresh == "item":
            return [self.insert(x, r) for x, r in zip(xs, refs)]
        out = self._insert_batch(xs, refs)
        self.refresh_pending()
        return out

    def _check_rows(self, xs: np.ndarray) -> np.ndarray:
        """:meth:`_check` of every row at once, before any row is inserted (a bad row inserts nothing)."""
        x = np.asarray(xs, dtype=np.float64)
        x = x.reshape(len(x), -1)
        if self.dim is None:
            self._allocate(x.shape[1])
        if x.shape[1] != self.dim:
            raise ValueError(f"embedding has {x.shape[1]} values, the memory holds {self.dim}-d points")
        if self._ball is not None:
            # the row sums may round differently from _check's dot product: rows near the boundary
            # are judged again by _check's own formula, so the same rows are refused
            r = self.curvature * (x * x).sum(axis=1)
            for i in np.flatnonzero(r >= 1.0 - 1e-9).tolist():
                if self.curvature * float(x[i] @ x[i]) >= 1.0:
                    raise ValueError("embedding lies on or outside the Poincare ball; project it first")
        return x

    def _insert_batch(self, xs: np.ndarray, refs: Any) -> list[Insertion]:
        """``[self.insert(x, r, defer_refresh=True) for x, r in zip(xs, refs)]``, the same decisions and slots, faster.

        With the refresh deferred, the centres stay fixed during a batch except the
        ones a new cluster sets, so d_E of every item to every centre is one
        (N, n, D) call, and a new cluster adds one column for the items after it;
        d_S of each item to its nearest centre is one call too (again per item only
        where a new cluster became its nearest). The expressions are the ones
        :meth:`nearest` and :meth:`structural_distance` evaluate per item, reduced
        along the same axis, so argmin ties and comparisons resolve alike.
        """
        refs = refs if hasattr(refs, "__len__") else list(refs)
        x = np.asarray(xs, dtype=np.float64)
        x = x[: min(len(x), len(refs))]
        if len(x) == 0:
            return []
        x = self._check_rows(x)
        n_items = len(x)
        self.offered += n_items
        nc = self.num_clusters
        if nc:
            d_e = np.linalg.norm(self.centres[None, :nc] - x[:, None, :], axis=2)  # (N, n): nearest()'s formula per row
            near = np.argmin(d_e, axis=1)
            d_near = d_e[np.arange(n_items), near]
            d_s = self.structural_distance(x, self.centres[near])  # d_S to the nearest centre, row by row
        else:
            near = np.full(n_items, -1)
            d_near = np.full(n_items, np.inf)
            d_s = np.zeros(n_items)
        near_l: list[int] = near.tolist()  # plain ints and floats: per-item numpy scalars cost more than the rule
        d_near_l: list[float] = d_near.tolist()
        d_s_l: list[float | None] = d_s.tolist()
        sizes: list[int] = self.sizes.tolist()
        total = sum(sizes)
        budget, tau, cap_c = self.budget, self.tau, self.max_clusters
        counts, pending = self.counts, self._pending
        emb, ref_rows, centres, centre_dist = self.emb, self.refs, self.centres, self.centre_dist
        out: list[Insertion] = []

        def give_up_slot() -> None:
            # _give_up_slot on the plain-int sizes: the fullest (lowest index among ties) drops its member
            # closest to its centre, its last member fills the hole
            d = max(range(nc), key=sizes.__getitem__)
            last = sizes[d] - 1
            j = int(np.argmin(centre_dist[d, : last + 1]))
            emb[d, j] = emb[d, last]
            ref_rows[d, j] = ref_rows[d, last]
            centre_dist[d, j] = centre_dist[d, last]
            sizes[d] = last
            pending.add(d)

        try:
            for i in range(n_items):
                xi, ref = x[i], refs[i]
                full = total >= budget
                k = near_l[i]
                if k < 0 or (d_near_l[i] > tau and nc < cap_c):
                    if full:
                        give_up_slot()
                    else:
                        total += 1
                    k = nc
                    nc += 1
                    emb[k, 0] = xi
                    ref_rows[k, 0] = ref
                    sizes[k] = 1
                    centres[k] = xi
                    centre_dist[k, 0] = 0.0
                    counts["created"] += 1
                    out.append(Insertion("created", k, 0))
                    if i + 1 < n_items:
                        # the new centre's column for the items still to come; argmin keeps the lower index on
                        # ties, so the new (highest) index wins only when strictly nearer
                        col = np.linalg.norm(xi[None, :] - x[i + 1 :], axis=1)
                        for j in np.flatnonzero(col < d_near[i + 1 :]).tolist():
                            near_l[i + 1 + j] = k
                            d_near_l[i + 1 + j] = d_near[i + 1 + j] = col[j]
                            d_s_l[i + 1 + j] = None  # d_S to the new centre, measured if needed
                    continue
                n = sizes[k]
                d_new = d_s_l[i]
                if d_new is None:
                    d_new = float(self.structural_distance(xi[None, :], centres[k])[0])
                outcome: Outcome
                if not full or n < budget // max(nc, 1):
                    if full:
                        give_up_slot()  # never cluster k: it is below F, the fullest is above
                    else:
                        total += 1
                    slot, outcome = n, "appended" if not full else "reclaimed"
                    sizes[k] = n + 1
                else:
                    j = int(np.argmin(centre_dist[k, :n]))
                    if not d_new > centre_dist[k, j]:
                        counts["rejected"] += 1
                        out.append(Insertion("rejected", k, None))
                        continue
                    slot, outcome = j, "replaced"
                emb[k, slot] = xi
                ref_rows[k, slot] = ref
                centre_dist[k, slot] = d_new
                counts[outcome] += 1
                pending.add(k)
                out.append(Insertion(outcome, k, slot))
        finally:  # the plain-int state goes back even if a write fails, as insert() leaves it after each item
            self.num_clusters = nc
            self.sizes[:] = sizes
        return out

    # ---- replay ----------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.sizes.sum())

    def _occupied(self) -> np.ndarray:
        """Flat (cluster * capacity + slot) indices of the stored items, cluster-major."""
        slots = np.arange(self.budget)[None, :] < self.sizes[:, None]
        return np.flatnonzero(slots)

    def stored(self) -> tuple[np.ndarray, np.ndarray]:
        """(refs, embeddings) of every stored item, cluster-major."""
        flat = self._occupied()
        return self.refs.reshape(-1)[flat].copy(), self.emb.reshape(-1, self.dim or 0)[flat].copy()

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``min(n, len)`` references drawn uniformly without replacement from the union of clusters."""
        flat = self._occupied()
        if len(flat) == 0 or n <= 0:
            return self.refs.reshape(-1)[:0].copy()
        pick = rng.choice(flat, size=min(n, len(flat)), replace=False)
        return self.refs.reshape(-1)[pick].copy()

    # ---- inspection --------------------------------------------------------------------
    def summary(self, scene_names: list[str] | None = None) -> dict[str, Any]:
        clusters = []
        for k in range(self.num_clusters):
            n = int(self.sizes[k])
            scenes, counts = np.unique(self.refs[k, :n]["scene"], return_counts=True)
            names = [scene_names[int(s)] if scene_names and int(s) < len(scene_names) else str(int(s)) for s in scenes]
            centre = self.centres[k]
            entry: dict[str, Any] = {
                "id": k,
                "size": n,
                "scenes": {nm: int(c) for nm, c in zip(names, counts)},
                "centre_norm": float(np.linalg.norm(centre)),
                "mean_dist_to_centre": float(self.centre_dist[k, :n].mean()) if n else 0.0,
            }
            if self._ball is not None:
                entry["centre_radius"] = float(self._ball.radius(centre[None, :])[0])
            clusters.append(entry)
        return {
            "kind": "clusters",
            "geometry": self.geometry,
            "curvature": self.curvature,
            "tau": self.tau,
            "max_clusters": self.max_clusters,
            "capacity_per_cluster": self.capacity,
            "budget": self.budget,
            "fair_quota": self.fair_quota(),
            "offered": self.offered,
            "size": len(self),
            "counts": dict(self.counts),
            "clusters": clusters,
        }

    # ---- state -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The configuration and the occupied slots only (a cluster's row has room for all B items)."""
        import torch

        refs, emb = self.stored()
        flat = self._occupied()
        return {
            "config": {
                "max_clusters": self.max_clusters,
                "capacity": self.capacity,
                "tau": self.tau,
                "geometry": self.geometry,
                "curvature": self.curvature,
                "karcher_iters": self.karcher_iters,
                "budget": self.budget,
            },
            "dim": self.dim,
            "num_clusters": self.num_clusters,
            "offered": self.offered,
            "sizes": torch.from_numpy(self.sizes.copy()),
            "stored_refs": samples_to_state(refs),
            "stored_emb": torch.from_numpy(emb),
            "stored_centre_dist": torch.from_numpy(self.centre_dist.reshape(-1)[flat].copy()),
            "centres": torch.from_numpy(self.centres.copy()),
            "counts": dict(self.counts),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        cfg = state["config"]
        mine = {"max_clusters": self.max_clusters, "capacity": self.capacity, "tau": self.tau, "geometry": self.geometry, "budget": self.budget}
        saved = {**cfg, "budget": cfg.get("budget", cfg["max_clusters"] * cfg["capacity"])}
        if any(saved[k] != v for k, v in mine.items()):
            raise ValueError(f"memory state was saved with {saved}, this memory is {mine}")
        self.num_clusters = int(state["num_clusters"])
        self.sizes = state["sizes"].numpy().astype(np.int64).copy()
        self.counts = {**{k: 0 for k in self.counts}, **dict(state["counts"])}
        if state["dim"] is not None:
            self._allocate(int(state["dim"]))
        else:
            self.dim = None
        self.centres = state["centres"].numpy().copy()
        self.refs = np.zeros((self.max_clusters, self.budget), dtype=SAMPLE_DTYPE)
        self.centre_dist = np.zeros((self.max_clusters, self.budget))
        if "stored_refs" in state:
            flat = self._occupied()
            self.refs.reshape(-1)[flat] = samples_from_state(state["stored_refs"])
            if self.dim:
                self.emb.reshape(-1, self.dim)[flat] = state["stored_emb"].numpy()
            self.centre_dist.reshape(-1)[flat] = state["stored_centre_dist"].numpy()
            self.offered = int(state.get("offered", len(self)))
        else:  # checkpoints before the shared budget: full (C, M) arrays
            m = cfg["capacity"]
            self.refs[:, :m] = samples_from_state(state["refs"]).reshape(self.max_clusters, m)
            if self.dim:
                self.emb[:, :m] = state["emb"].numpy()
            self.centre_dist[:, :m] = state["centre_dist"].numpy()
            self.offered = len(self)
