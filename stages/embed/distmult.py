"""Optional: pre-train the R-GCN by DistMult link prediction, then freeze it.

The R-GCN (as the embed stage builds it) encodes each training graph; a
DistMult decoder scores a triple (s, r, o) as sum_k h_s[k] R_r[k] h_o[k] with
a learned diagonal R_r per relation. Every edge of the graph is a positive;
``negatives`` corruptions per edge replace its object (or, with probability
1/2, its subject) by a random node of the same graph. Loss: binary
cross-entropy with logits; Adam; a fixed number of epochs. Shuffling and
corruptions come from a generator seeded by ``seed``, so the same graphs
and settings give the same weights file.

``hyperdcm-pipe embed pretrain --scenes A..C`` runs this on the committed
graph entries of those scenes and writes the file; the embed stage loads it
with ``weights_path`` + ``weights_sha256`` (the digest makes the file's
content part of the embed key) and checks that its relations and model
shape match.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch
from torch import nn

from pipeline.errors import ConfigError
from stages.embed.config import EmbedConfig
from pipeline.filehash import sha256_file

FORMAT = "hyperdcm-rgcn-distmult/1"


def _graphs(tables: Sequence[pa.Table]) -> list[tuple[list[str], list[int], list[int], list[int]]]:
    out = []
    for t in tables:
        cols = [t.column(c).to_pylist() for c in ("nodes", "edge_src", "edge_dst", "edge_type")]
        # an edge, and a second node to corrupt it with: in a one-node graph (a self-loop, 'tree left of tree')
        # every corruption is the positive itself, labelled both true and false
        out += [g for g in zip(*cols) if g[1] and len(g[0]) > 1]
    return out


def pretrain(
    tables: Sequence[pa.Table],
    relations: list[str],
    cfg: EmbedConfig,
    epochs: int = 20,
    lr: float = 0.05,
    negatives: int = 4,
    batch_graphs: int = 16,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train on the graphs of ``tables`` (graph-stage rows); returns the weights payload."""
    if not 0 < lr < math.inf or seed < 0:
        raise ConfigError(f"embed pretrain: --lr must be a finite number > 0 and --seed >= 0, got lr {lr}, seed {seed}")
    from stages.embed.model import RGCNEncoder, collate, seeded_init_
    from stages.embed.text import make_text_encoder

    graphs = _graphs(tables)
    if not graphs:
        raise ConfigError("embed pretrain: the chosen scenes have no graph with an edge between two nodes to learn from")
    R = len(relations)
    encoder = make_text_encoder(cfg.text_encoder, cfg.hash_dim, cfg.ngram_min, cfg.ngram_max)
    feats = [encoder.encode(g[0]) for g in graphs]
    history: list[dict[str, float]] = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        was = torch.are_deterministic_algorithms_enabled()
        torch.use_deterministic_algorithms(True)
        try:
            model = RGCNEncoder(encoder.dim, R * (2 if cfg.add_inverse else 1), cfg.hidden_dim, cfg.dim,
                                cfg.num_layers, cfg.num_bases, cfg.activation)
            seeded_init_(model, cfg.seed)
            gen = torch.Generator().manual_seed(seed)
            rel = nn.Parameter(1.0 + 0.1 * torch.randn(R, cfg.dim, generator=gen))
            opt = torch.optim.Adam([*model.parameters(), rel], lr=lr)
            bce = nn.BCEWithLogitsLoss()
            model.train()
            for epoch in range(epochs):
                order = torch.randperm(len(graphs), generator=gen).tolist()
                loss_sum, hits, total, steps = 0.0, 0, 0, 0
                for start in range(0, len(order), batch_graphs):
                    idx = order[start : start + batch_graphs]
                    batch = collate([feats[i] for i in idx], [graphs[i][1:] for i in idx], R, cfg.add_inverse)
                    h = model.node_states(batch.x, batch.edge_index, batch.edge_type)
                    s, o, r, lo, size = _positives([graphs[i] for i in idx])
                    k = negatives
                    rs = torch.from_numpy(np.repeat(r, k))
                    ns = torch.from_numpy(np.repeat(s, k))
                    no = torch.from_numpy(np.repeat(o, k))
                    lo_k, size_k = lo.repeat_interleave(k), size.repeat_interleave(k)
                    subj = torch.rand(len(ns), generator=gen) < 0.5
                    # a random *other* node of the same graph replaces the subject or the object
                    local = torch.where(subj, ns, no) - lo_k
                    shift = 1 + (torch.rand(len(ns), generator=gen) * (size_k - 1)).long()
                    pick = lo_k + (local + shift) % size_k
                    ns = torch.where(subj, pick, ns)
                    no = torch.where(subj, no, pick)
                    pos = (h[torch.from_numpy(s)] * rel[torch.from_numpy(r)] * h[torch.from_numpy(o)]).sum(-1)
                    neg = (h[ns] * rel[rs] * h[no]).sum(-1)
                    loss = bce(torch.cat([pos, neg]), torch.cat([torch.ones_like(pos), torch.zeros_like(neg)]))
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    loss_sum += loss.item()
                    steps += 1
                    with torch.no_grad():
                        hits += int((pos.repeat_interleave(k) > neg).sum())
                        total += len(neg)
                if not math.isfinite(loss_sum):
                    # the weights are NaN from here on: the file would embed every graph as NaN
                    raise ConfigError(
                        f"embed pretrain: training diverged (loss {loss_sum / steps} in epoch {epoch + 1}) at --lr {lr}; "
                        "lower --lr (0.05 is the default); no weights file was written"
                    )
                history.append({"epoch": epoch + 1, "loss": loss_sum / steps, "pos_beats_neg": hits / max(total, 1)})
                if log:
                    log(f"epoch {epoch + 1}/{epochs}: loss {loss_sum / steps:.4f}, positives outscore negatives {hits / max(total, 1):.1%}")
        finally:
            torch.use_deterministic_algorithms(was)
    if not all(bool(torch.isfinite(v).all()) for v in [*model.state_dict().values(), rel]):
        raise ConfigError(
            f"embed pretrain: training diverged (its last step left non-finite weights) at --lr {lr}; lower --lr "
            "(0.05 is the default); no weights file was written"
        )
    return {
        "format": FORMAT,
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
        "relation_diag": rel.detach().clone(),
        "relations": list(relations),
        "model_shape": cfg.model_shape(),
        "train": {"seed": seed, "epochs": epochs, "lr": lr, "negatives": negatives, "graphs": len(graphs), "history": history},
    }


def _positives(graphs: Sequence[tuple]) -> tuple[np.ndarray, np.ndarray, np.ndarray, torch.Tensor, torch.Tensor]:
    """Global (subject, object, relation) indices of the batch's edges, and each edge's graph node range."""
    s, o, r, lo, size = [], [], [], [], []
    off = 0
    for names, src, dst, typ in graphs:
        n = len(names)
        s += [off + a for a in src]
        o += [off + b for b in dst]
        r += list(typ)
        lo += [off] * len(src)
        size += [n] * len(src)
        off += n
    as_np = (lambda v: np.asarray(v, dtype=np.int64))
    return as_np(s), as_np(o), as_np(r), torch.tensor(lo, dtype=torch.int64), torch.tensor(size, dtype=torch.int64)




def save_weights(payload: dict[str, Any], path: Path) -> str:
    """Write the payload; returns the file's sha256 (for ``weights_sha256``)."""
    from pipeline.temporaries import write_atomic

    # a name of its own: two pretrains writing one path must not tear each other's file, and a
    # failed write must not leave a half file behind (the config pins the file's sha256)
    write_atomic(path, lambda f: torch.save(payload, f))
    return sha256_file(path)


def load_weights(model: nn.Module, cfg: EmbedConfig, relations: list[str]) -> dict[str, Any]:
    """Load a pretrain file into ``model`` after checking digest, relations and shape."""
    assert cfg.weights_path is not None
    path = Path(cfg.weights_path).expanduser()
    if not path.is_file():
        raise ConfigError(f"stages.embed.weights_path: {path} does not exist; write it with `hyperdcm-pipe embed pretrain`")
    digest = sha256_file(path)
    if digest != cfg.weights_sha256:
        raise ConfigError(f"stages.embed.weights_sha256 does not match {path} (its sha256 is {digest}); update the config")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ConfigError(f"stages.embed.weights_path: {path} is not a `hyperdcm-pipe embed pretrain` file")
    if list(payload["relations"]) != list(relations):
        raise ConfigError(
            f"stages.embed.weights_path: {path} was trained for relations {payload['relations']}, "
            f"the graph entries have {relations}; pretrain again"
        )
    want, have = cfg.model_shape(), payload["model_shape"]
    diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
    if diff:
        raise ConfigError(f"stages.embed.weights_path: {path} was trained with other settings (file, config): {diff}")
    model.load_state_dict(payload["state_dict"])
    return payload
