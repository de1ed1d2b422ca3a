"""Scoring captions against the simulator's ground truth.

Simulator recordings carry a ``/sim/ground_truth`` topic (JSON per camera
frame, stamped like the image: visible objects with category, bbox and pixel
count, and relations). The captioner never sees it; this module reads it
afterwards to measure how well captions name what is visible:

* precision: of the categories a caption names, the share that is visible;
* recall: of the visible categories, the share the caption names (also per
  size bucket of the category's largest visible instance, since a 5-pixel
  sliver is not something any captioner should be blamed for).

Used by the golden tests and ``benchmarks/bench_caption_triples.py``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stages.triples.rules import singular, tokens

GT_TOPIC = "/sim/ground_truth"
#: pixel-count buckets (lower bounds) for recall by size
SIZE_BUCKETS: tuple[int, ...] = (0, 10, 30, 100)


def read_ground_truth(path: Path, topic: str = GT_TOPIC) -> dict[int, dict[str, Any]]:
    """Ground-truth records of a recording by stamp (ns)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[int, dict[str, Any]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, msg in reader.iter_decoded_messages(topics=[topic]):
            rec = json.loads(msg.data)
            out[int(rec["stamp_ns"])] = rec
    return out


def named_categories(caption: str, categories: Iterable[str]) -> set[str]:
    """The categories a caption mentions (by word, plural or singular)."""
    cats = set(categories)
    return {w for w in (singular(t) for t in tokens(caption)) if w in cats}


def visible_categories(record: Mapping[str, Any], min_pixels: int = 0) -> dict[str, int]:
    """category -> pixels of its largest visible instance."""
    out: dict[str, int] = {}
    for o in record.get("objects", []):
        px = int(o.get("pixels", 0))
        if px >= min_pixels:
            out[o["category"]] = max(out.get(o["category"], 0), px)
    return out


def _bucket_label(lower: int) -> str:
    i = SIZE_BUCKETS.index(lower)
    return f"{lower}-{SIZE_BUCKETS[i + 1] - 1}px" if i + 1 < len(SIZE_BUCKETS) else f">={lower}px"


@dataclass
class CategoryScores:
    frames: int = 0
    true_pos: int = 0
    false_pos: int = 0
    false_neg: int = 0
    by_size_hit: dict[int, int] = field(default_factory=lambda: {b: 0 for b in SIZE_BUCKETS})
    by_size_all: dict[int, int] = field(default_factory=lambda: {b: 0 for b in SIZE_BUCKETS})
    false_pos_names: dict[str, int] = field(default_factory=dict)

    def add(self, named: set[str], visible: Mapping[str, int]) -> None:
        self.frames += 1
        vis = set(visible)
        self.true_pos += len(named & vis)
        self.false_pos += len(named - vis)
        self.false_neg += len(vis - named)
        for c in named - vis:
            self.false_pos_names[c] = self.false_pos_names.get(c, 0) + 1
        for c, px in visible.items():
            b = max(x for x in SIZE_BUCKETS if px >= x)
            self.by_size_all[b] += 1
            self.by_size_hit[b] += c in named

    @property
    def precision(self) -> float:
        n = self.true_pos + self.false_pos
        return self.true_pos / n if n else 1.0

    @property
    def recall(self) -> float:
        n = self.true_pos + self.false_neg
        return self.true_pos / n if n else 1.0

    def recall_from(self, min_bucket: int) -> float:
        hit = sum(v for b, v in self.by_size_hit.items() if b >= min_bucket)
        total = sum(v for b, v in self.by_size_all.items() if b >= min_bucket)
        return hit / total if total else 1.0

    def summary(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "precision": round(self.precision, 4),
            "recall": round(self.recall, 4),
            "recall_by_pixels": {
                _bucket_label(b): round(self.by_size_hit[b] / self.by_size_all[b], 4) if self.by_size_all[b] else None
                for b in SIZE_BUCKETS
            },
            "instances_by_pixels": {_bucket_label(b): self.by_size_all[b] for b in SIZE_BUCKETS},
            "false_positives": dict(sorted(self.false_pos_names.items(), key=lambda kv: -kv[1])),
        }


_INVERSE = {"left of": "right of", "right of": "left of", "in front of": "behind", "behind": "in front of", "next to": "next to", "near": "near"}


def ground_truth_triples(record: Mapping[str, Any]) -> set[tuple[str, str, str]]:
    """The frame's object-object relations by category, with their inverses
    ((a, left of, b) also as (b, right of, a)); 'in <room>' relations left out."""
    cat = {o["id"]: o["category"] for o in record.get("objects", [])}
    out: set[tuple[str, str, str]] = set()
    for r in record.get("relations", []):
        s, p, o = r["subject"], r["predicate"], r["object"]
        if s in cat and o in cat:
            out.add((cat[s], p, cat[o]))
            if p in _INVERSE:
                out.add((cat[o], _INVERSE[p], cat[s]))
    return out


@dataclass
class RelationScores:
    """How many caption triples between two named objects the ground truth states
    (floor/ground triples, which the ground truth does not have, are not counted)."""

    stated: int = 0
    confirmed: int = 0
    by_predicate: dict[str, list[int]] = field(default_factory=dict)

    def add(self, triples: Iterable[tuple[str, str, str]], record: Mapping[str, Any], categories: Iterable[str]) -> None:
        cats = set(categories)
        truth = ground_truth_triples(record)
        for t in triples:
            if t[0] in cats and t[2] in cats:
                ok = t in truth
                self.stated += 1
                self.confirmed += ok
                tally = self.by_predicate.setdefault(t[1], [0, 0])
                tally[0] += 1
                tally[1] += ok

    @property
    def precision(self) -> float:
        return self.confirmed / self.stated if self.stated else 1.0

    def summary(self) -> dict[str, Any]:
        return {
            "triples": self.stated,
            "precision": round(self.precision, 4),
            "by_predicate": {p: round(c / n, 4) for p, (n, c) in sorted(self.by_predicate.items())},
        }
