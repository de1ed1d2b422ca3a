"""The ``graph`` stage: one typed scene graph per frame from its triples.

Nodes are the distinct normalised entity names of the frame's triples (in
order of first mention); each kept triple is one directed edge subject ->
object (a self-loop when both name the same category, e.g. two trees) whose type is the canonical relation of its predicate (see
:mod:`stages.graph.vocab`). The relation list, synonyms and catch-all are
config, so they are part of the key; the edge-type names are written to the
entry's report as ``info["relations"]`` for the stages downstream, and into
the ``edge_type`` field metadata of every part (key ``relations``, a JSON list).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from pipeline.stage import Stage, StageContext
from schemas.frame_ref import FRAME_REF_COLUMNS
from schemas.graphs import EDGE_TYPE_NAMES, GRAPHS
from schemas.table import TableSchema
from stages.graph.config import GraphConfig
from stages.graph.vocab import RelationVocabulary, normalize_entity, normalize_text
from stages.llm_client.quality_shares import QualityShares, Share

if TYPE_CHECKING:
    import pyarrow as pa


class FrameGraph:
    """Builds one frame's graph; counts what it drops into ``counts``."""

    def __init__(self, cfg: GraphConfig, vocab: RelationVocabulary, counts: Counter, unknown: Counter) -> None:
        self.cfg, self.vocab, self.counts, self.unknown = cfg, vocab, counts, unknown

    def build(self, triples: list[dict]) -> dict:
        nodes: dict[str, int] = {}
        seen: set[tuple[int, int, int]] = set()
        src: list[int] = []
        dst: list[int] = []
        typ: list[int] = []
        n_unknown = 0
        for t in triples:
            self.counts["triples"] += 1
            s = normalize_entity(t.get("subject") or "", self.cfg.determiners, self.cfg.entity_aliases)
            o = normalize_entity(t.get("object") or "", self.cfg.determiners, self.cfg.entity_aliases)
            if not s or not o:
                self.counts["dropped_empty_entity"] += 1
                continue
            if s == o:
                self.counts["self_loops"] += 1
                if not self.cfg.keep_self_loops:
                    self.counts["dropped_self_loop"] += 1
                    continue
            pred = t.get("predicate") or ""
            r = self.vocab.lookup(pred)
            if r is None:
                self.counts["unknown_predicates"] += 1
                self.unknown[normalize_text(pred)] += 1
                n_unknown += 1
                if self.cfg.drop_unknown:
                    continue
                r = self.vocab.catch_all_index
            i = nodes.setdefault(s, len(nodes))
            j = nodes.setdefault(o, len(nodes))
            if self.cfg.dedupe:
                if (i, r, j) in seen:
                    self.counts["dropped_duplicate"] += 1
                    continue
                seen.add((i, r, j))
            src.append(i)
            dst.append(j)
            typ.append(r)
        return {
            "nodes": list(nodes),
            "edge_src": src,
            "edge_dst": dst,
            "edge_type": typ,
            "num_nodes": len(nodes),
            "num_edges": len(src),
            "num_unknown": n_unknown,
        }


EMPTY_GRAPHS_FIX = (
    "the captions name no objects the triples could link; grayscale (mono8/mono16/Bayer) and real camera images "
    "need a captioning model: caption.backend = \"transformers\" (caption.transformers.model = a vision-language "
    "model) or \"openai\" (any OpenAI-compatible server)"
)


#: triples lost before they became edges, as a share of all triples; the graph rows stay as they are, but a
#: high share is silent damage (names that are only determiners or punctuation, a determiner list that swallows names)
SHARES = QualityShares(
    stage="graph",
    shares=(
        Share(
            "dropped_empty_entity", "triples", "empty_entity_fraction",
            "triples dropped because their subject or object is empty once normalised",
        ),
    ),
    fix="look at the triples entry's answers (the backend's prompt, stages.triples.<backend>.prompt) and at "
    "stages.graph.determiners and entity_aliases, or set stages.graph.quality_warn_above",
)  # fmt: skip


def empty_share(empty: int, frames: int) -> str:
    return f"{empty} of {frames} scene graphs ({100 * empty / frames:.0f} %) are empty, so their embeddings are z = 0"


class GraphStage(Stage[GraphConfig]):
    name = "graph"
    # 3: accented Latin entities fold to plain letters ("café" is "cafe"), names in other scripts are kept
    version = "3"
    config_model = GraphConfig
    inputs = ("triples",)
    output = GRAPHS

    #: a scene with more empty graphs than this share is warned about on the summary line and in the manifest
    MOSTLY_EMPTY = 0.5

    def output_schema(self, config: GraphConfig) -> TableSchema:
        # the relation names travel with the parts, so edge_type reads without the manifest
        names = json.dumps(config.vocabulary().names)
        return GRAPHS.with_metadata("edge_type", {EDGE_TYPE_NAMES: names})

    @classmethod
    def scene_summary(cls, reports: list[dict[str, Any]]) -> str | None:
        frames = sum(r.get("counters", {}).get("frames", 0) for r in reports)
        empty = sum(r.get("counters", {}).get("empty_graphs", 0) for r in reports)
        lines = []
        if frames and empty > cls.MOSTLY_EMPTY * frames:
            lines.append(f"{empty_share(empty, frames)}: {EMPTY_GRAPHS_FIX}")
        dropped = SHARES.summary(reports)  # None for entries made before the share was recorded
        if dropped:
            lines.append(dropped)
        return "; ".join(lines) or None

    def run(self, ctx: StageContext[GraphConfig]) -> Iterator[pa.RecordBatch]:
        import pyarrow as pa

        cfg = ctx.config
        vocab = cfg.vocabulary()
        ignored = sorted(p for p, t in cfg.synonyms.items() if normalize_text(t) not in vocab.relations)
        if ignored:
            ctx.report.warn(f"graph: {len(ignored)} synonyms point at no configured relation and are ignored: {ignored[:8]}")
        counts: Counter = Counter()
        unknown: Counter = Counter()
        per_type: Counter = Counter()
        builder = FrameGraph(cfg, vocab, counts, unknown)
        src = ctx.inputs["triples"]
        ctx.progress.set_total(src.num_rows)
        cols = [*FRAME_REF_COLUMNS, "triples", "parsed"]
        for batch in src.iter_batches(columns=cols, batch_size=2048):
            triples = batch.column("triples").to_pylist()
            parsed = batch.column("parsed").to_pylist()
            rows = [builder.build(t or []) for t in triples]
            for row, ok in zip(rows, parsed):
                counts["frames"] += 1
                counts["unparsed_frames"] += 0 if ok else 1
                counts["empty_graphs"] += 0 if row["num_nodes"] else 1
                counts["edges"] += row["num_edges"]
                counts["nodes"] += row["num_nodes"]
                per_type.update(row["edge_type"])
            data = {c: batch.column(c) for c in FRAME_REF_COLUMNS}
            for field in GRAPHS.arrow.names[len(FRAME_REF_COLUMNS):]:
                data[field] = [r[field] for r in rows]
            yield pa.RecordBatch.from_pydict(data, schema=GRAPHS.arrow)
            ctx.progress.advance(batch.num_rows)
        for name in ("frames", "triples", "edges", "nodes", "empty_graphs", "unparsed_frames", "unknown_predicates",
                     "self_loops", "dropped_empty_entity", "dropped_self_loop", "dropped_duplicate"):
            ctx.report.count(name, counts[name])
        ctx.report.info["relations"] = vocab.names
        ctx.report.info["catch_all_index"] = vocab.catch_all_index
        ctx.report.info["edges_per_type"] = {vocab.names[i]: per_type[i] for i in range(vocab.num_types)}
        ctx.report.info["unknown_top"] = dict(unknown.most_common(20))
        if counts["frames"] and counts["empty_graphs"] > self.MOSTLY_EMPTY * counts["frames"]:
            ctx.report.count("mostly_empty", 1)
            ctx.report.warn(f"graph: {empty_share(counts['empty_graphs'], counts['frames'])}: {EMPTY_GRAPHS_FIX}")
        for warning in SHARES.record(ctx.report.info, ctx.report.counters, cfg.quality_warn_above):
            ctx.report.count("many_empty_entities", 1)
            ctx.report.warn(warning)
        if counts["triples"] and counts["unknown_predicates"]:
            share = counts["unknown_predicates"] / counts["triples"]
            if share > 0.2:
                ctx.report.warn(
                    f"graph: {share:.0%} of predicates are unknown (typed '{vocab.catch_all}'); most common: "
                    f"{', '.join(list(dict(unknown.most_common(5))))}; add them to stages.graph.synonyms"
                )
