"""Reading triples out of what an LLM answered, tolerantly.

Accepted, in this order (the first that yields triples wins):

1. JSON, bare or inside a ```json fenced block, or embedded in prose
   ("Here you go: [...]"): an array of ``[s, p, o]`` arrays, of objects with
   subject/predicate/object keys (also s/p/o, head/relation/tail, ...), or
   an object holding such an array under "triples"/"relations"/...;
   Python-style literals (single quotes, trailing commas) are accepted too;
2. ``(s, p, o)`` tuples, one per line or several on a line;
3. ``s | p | o`` lines.

A ``<think>...</think>`` block (Qwen3 and other reasoning models) is
skipped. An empty JSON array means "no relations" and parses to ``[]``;
text with nothing triple-like in it parses to ``None`` (the caller retries
once, then stores the frame with ``parsed = False``). With ``strict`` (a
request that carried the answer's JSON schema) only JSON is read.

Entities go through the same normalisation as the rules parser (articles
and plurals dropped, lower case); predicates are mapped onto the vocabulary
where a synonym is known (:func:`stages.triples.vocab.canonical_predicate`).
"""

from __future__ import annotations

import ast
import json
import re
from typing import Any

from stages.triples.rules import entity, tokens
from stages.triples.vocab import canonical_predicate

Triple = tuple[str, str, str]

_THINK = re.compile(r"<think>.*?(</think>|$)", re.S | re.I)
_FENCE = re.compile(r"```[a-zA-Z0-9_-]*\s*\n?(.*?)```", re.S)
_TUPLE = re.compile(r"\(\s*([^(),\n]+?)\s*,\s*([^(),\n]+?)\s*,\s*([^(),\n]+?)\s*\)")
_PIPE = re.compile(r"^\s*(?:[-*\d.)]+\s*)?([^|\n]+?)\s*\|\s*([^|\n]+?)\s*\|\s*([^|\n]+?)\s*$", re.M)
_TRAILING_COMMA = re.compile(r",\s*([\]}])")

_S_KEYS = ("subject", "s", "head", "source", "from", "entity1", "subj")
_P_KEYS = ("predicate", "p", "relation", "rel", "relationship", "r", "edge", "pred")
_O_KEYS = ("object", "o", "tail", "target", "to", "entity2", "obj")
#: deeper than any triples answer nests ({"triples": [{"subject": ...}]} is 3); past it a span is not
#: triples, and scanning on would cost time quadratic in the answer's length on "[[[[..." garbage
_MAX_DEPTH = 32

_LIST_KEYS = ("triples", "relations", "relationships", "edges", "scene_graph", "graph", "result", "results", "data")


class ParseStats:
    """Counters of one parse, for the manifest."""

    def __init__(self) -> None:
        self.unknown_predicates = 0


def _clean(text: str) -> str:
    return text.strip().strip("\"'`").strip()


def _norm_entity(text: Any) -> str | None:
    if not isinstance(text, (str, int, float)):
        return None
    words = tokens(_clean(str(text)).lower())
    # "chair 2" is an instance label of a chair (names are category-level), not a thing called "2"
    while len(words) > 1 and words[-1].isdigit():
        words.pop()
    return entity(words)


def make_triple(s: Any, p: Any, o: Any, stats: ParseStats | None = None) -> Triple | None:
    if not isinstance(p, str):
        return None
    subj, obj = _norm_entity(s), _norm_entity(o)
    pred, known = canonical_predicate(_clean(p))
    if not subj or not obj or not pred:
        return None
    if not known and stats is not None:
        stats.unknown_predicates += 1
    return subj, pred, obj


def _from_item(item: Any, stats: ParseStats | None) -> Triple | None:
    if isinstance(item, (list, tuple)) and len(item) == 3:
        return make_triple(*item, stats=stats)
    if isinstance(item, dict):
        low = {str(k).lower(): v for k, v in item.items()}
        s = next((low[k] for k in _S_KEYS if k in low), None)
        p = next((low[k] for k in _P_KEYS if k in low), None)
        o = next((low[k] for k in _O_KEYS if k in low), None)
        if s is not None and p is not None and o is not None:
            return make_triple(s, p, o, stats)
    if isinstance(item, str):
        m = _TUPLE.search(item) or _PIPE.search(item)
        if m:
            return make_triple(*m.groups(), stats=stats)
        parts = [x for x in item.split(",")]
        if len(parts) == 3:
            return make_triple(*parts, stats=stats)
    return None


def _from_json(value: Any, stats: ParseStats | None) -> list[Triple] | None:
    """Triples of a decoded JSON value; None when it is not triple-shaped."""
    if isinstance(value, dict):
        low = {str(k).lower(): v for k, v in value.items()}
        for k in _LIST_KEYS:
            if k in low and isinstance(low[k], list):
                return _from_json(low[k], stats)
        t = _from_item(value, stats)
        return [t] if t else None
    if isinstance(value, list):
        if not value:
            return []
        if len(value) == 3 and all(isinstance(x, str) for x in value) and not any(_TUPLE.search(x) for x in value):
            t = make_triple(*value, stats=stats)  # one bare triple
            return [t] if t else None
        out = [t for t in (_from_item(x, stats) for x in value) if t]
        return out or None
    return None


def _load_loose(text: str) -> Any:
    # json raises RecursionError, not ValueError, on arrays nested a thousand deep: unreadable, not a crash
    try:
        return json.loads(text)
    except (ValueError, RecursionError):
        pass
    fixed = _TRAILING_COMMA.sub(r"\1", text)
    try:
        return json.loads(fixed)
    except (ValueError, RecursionError):
        pass
    try:
        return ast.literal_eval(fixed)
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        return None


def _balanced_spans(text: str) -> list[str]:
    """Top-level [...] and {...} spans of ``text``, outermost first."""
    spans = []
    i, n = 0, len(text)
    while i < n:
        ch = text[i]
        if ch in "[{":
            depth, j, quote, closed = 0, i, "", False
            while j < n:
                c = text[j]
                if quote:
                    if c == "\\":
                        j += 1
                    elif c == quote:
                        quote = ""
                elif c in "\"'":
                    # an apostrophe inside a word ("don't") is not a quote
                    if c == '"' or not (j > 0 and text[j - 1].isalnum()):
                        quote = c
                elif c in "[{":
                    depth += 1
                    if depth > _MAX_DEPTH:
                        break
                elif c in "]}":
                    depth -= 1
                    if depth == 0:
                        spans.append(text[i : j + 1])
                        closed = True
                        break
                j += 1
            i = j + 1 if closed else i + 1
        else:
            i += 1
    return spans


def without_thinking(text: str) -> str:
    """``text`` less any ``<think>`` block: what the model answered, not how it got there."""
    return _THINK.sub("", text).strip()


def _dedup(ts: list[Triple]) -> list[Triple]:
    seen: set[Triple] = set()
    out = []
    for t in ts:
        if t not in seen:
            seen.add(t)
            out.append(t)
    return out


def parse_llm_triples(text: str, stats: ParseStats | None = None, strict: bool = False) -> list[Triple] | None:
    """Triples in an LLM answer; ``[]`` for an explicit empty answer, ``None`` if unparsable.

    ``strict``: the answer was asked to follow the JSON schema, so only JSON is
    read (the whole answer, or one fenced block): no JSON inside prose, no
    tuples, no pipes.
    """
    if not text:
        return None
    body = without_thinking(text)
    if strict:
        fenced = _FENCE.fullmatch(body)
        value = _load_loose((fenced.group(1) if fenced else body).strip())
        got = _from_json(value, stats) if value is not None else None
        return _dedup(got) if got is not None else None
    candidates = [m.group(1) for m in _FENCE.finditer(body)] + [body]
    for cand in candidates:
        for span in [cand.strip()] + _balanced_spans(cand):
            if not span or span[0] not in "[{":
                continue
            value = _load_loose(span)
            if value is None:
                continue
            got = _from_json(value, stats)
            if got is not None:
                return _dedup(got)
    tuples = [make_triple(*m.groups(), stats=stats) for m in _TUPLE.finditer(body)]
    found = [t for t in tuples if t]
    if found:
        return _dedup(found)
    piped = [make_triple(*m.groups(), stats=stats) for m in _PIPE.finditer(body)]
    found = [t for t in piped if t]
    if found:
        return _dedup(found)
    return None
