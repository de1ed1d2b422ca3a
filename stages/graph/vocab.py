"""Text normalisation of entities and predicates, and the canonical relations.

Entities: NFKC with Latin accents folded ("café" is "cafe"), lower case,
anything but letters and digits (of any script) becomes a space, runs of spaces collapse, leading determiners ("a", "the", ...) go.
"The  Red-Chair." and "red chair" are the same node.

Predicates: normalised the same way, then looked up, in order,
1. in the canonical relation list (``relations``),
2. in the synonym table (``synonyms``: phrase -> canonical relation),
3. both again with leading filler words removed ("is", "located", ...:
   "is located to the left of" -> "to the left of" -> synonym "left of").
Anything else is the catch-all type and is counted.
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Mapping, Sequence

_NON_WORD = re.compile(r"[^0-9a-z]+")

# The predicates the triples stage emits (its small vocabulary), in a fixed order.
# "on", "in" and "part of" are the containment types (object on furniture, furniture in a room, room part of an area).
DEFAULT_RELATIONS: tuple[str, ...] = ("left of", "right of", "in front of", "behind", "next to", "on", "near", "in", "part of")

DEFAULT_SYNONYMS: dict[str, str] = {
    # left of / right of
    "to the left of": "left of",
    "on the left of": "left of",
    "at the left of": "left of",
    "left": "left of",
    "to left of": "left of",
    "on the left side of": "left of",
    "to the left side of": "left of",
    "to the right of": "right of",
    "on the right of": "right of",
    "at the right of": "right of",
    "right": "right of",
    "to right of": "right of",
    "on the right side of": "right of",
    "to the right side of": "right of",
    # in front of / behind
    "in front": "in front of",
    "front of": "in front of",
    "before": "in front of",
    "ahead of": "in front of",
    "facing": "in front of",
    "in the front of": "in front of",
    "behind of": "behind",
    "in back of": "behind",
    "back of": "behind",
    "at the back of": "behind",
    "in the back of": "behind",
    "beyond": "behind",
    # next to
    "beside": "next to",
    "besides": "next to",
    "alongside": "next to",
    "adjacent to": "next to",
    "next": "next to",
    "by the side of": "next to",
    "at the side of": "next to",
    # on
    "on top of": "on",
    "atop": "on",
    "upon": "on",
    "onto": "on",
    "resting on": "on",
    "placed on": "on",
    "sitting on": "on",
    "standing on": "on",
    "supported by": "on",
    "lying on": "on",
    # near
    "close to": "near",
    "by": "near",
    "nearby": "near",
    "around": "near",
    "near to": "near",
    "close by": "near",
    "in the vicinity of": "near",
    "not far from": "near",
    # in (containment in a room or zone)
    "inside": "in",
    "inside of": "in",
    "within": "in",
    "contained in": "in",
    # part of (a room of a building or area)
    "a part of": "part of",
    "belongs to": "part of",
    "belonging to": "part of",
}

DEFAULT_DETERMINERS: tuple[str, ...] = ("a", "an", "the", "this", "that", "these", "those", "some", "one")

# Words that precede a spatial phrase without changing it ("is located next to").
DEFAULT_FILLERS: tuple[str, ...] = (
    "is", "are", "was", "were", "be", "being", "it", "its", "located", "situated", "positioned",
    "placed", "standing", "sitting", "lying", "stands", "sits", "lies", "rests", "appears", "seen",
    "found", "kept", "set", "just", "directly", "right", "slightly", "also",
)


def fold_accents(text: str) -> str:
    """``text`` in NFKC with the accents of Latin letters removed ("café" -> "cafe", "Ｃｈａｉｒ" -> "Chair"),
    so an accented and a plain spelling name one thing. Marks on other scripts stay: there they are
    letters' parts (Devanagari vowel signs), not accents."""
    out: list[str] = []
    for ch in unicodedata.normalize("NFKD", text):
        if unicodedata.combining(ch) and out and out[-1].isascii() and out[-1].isalpha():
            continue
        out.append(ch)
    return unicodedata.normalize("NFKC", "".join(out))


def word_chars(text: str) -> str:
    """``text`` with everything but letters, digits and their combining marks (of any script) turned into
    spaces: an ASCII-only rule would turn "стул" into nothing, and a plain ``\\w`` splits "कुर्सी" at its
    vowel signs."""
    if text.isascii():
        return _NON_WORD.sub(" ", text.lower())
    return "".join(ch if ch.isalnum() or unicodedata.category(ch)[0] == "M" else " " for ch in text)


def normalize_text(text: str) -> str:
    """Accents folded, lower case, anything but letters and digits to spaces, spaces collapsed."""
    return " ".join(word_chars(fold_accents(text).casefold()).split())


def normalize_entity(text: str, determiners: Sequence[str] = DEFAULT_DETERMINERS, aliases: Mapping[str, str] | None = None) -> str:
    """The node name of an entity mention; '' when nothing is left."""
    words = normalize_text(text).split()
    dets = set(determiners)
    while words and words[0] in dets:
        words = words[1:]
    name = " ".join(words)
    if aliases:
        name = aliases.get(name, name)
    return name


class RelationVocabulary:
    """Maps free-text predicates to canonical relation indices; the catch-all is last."""

    def __init__(
        self,
        relations: Sequence[str] = DEFAULT_RELATIONS,
        synonyms: Mapping[str, str] | None = None,
        catch_all: str = "other",
        fillers: Sequence[str] = DEFAULT_FILLERS,
    ) -> None:
        self.relations = [normalize_text(r) for r in relations]
        if len(set(self.relations)) != len(self.relations) or "" in self.relations:
            raise ValueError(f"relations must be distinct, non-empty phrases: {list(relations)}")
        self.catch_all = normalize_text(catch_all)
        if self.catch_all in self.relations or not self.catch_all:
            raise ValueError(f"catch_all {catch_all!r} must be a new, non-empty name")
        self._index = {r: i for i, r in enumerate(self.relations)}
        self._synonyms: dict[str, int] = {}
        for phrase, target in (DEFAULT_SYNONYMS if synonyms is None else synonyms).items():
            t = normalize_text(target)
            if t not in self._index:
                continue  # a synonym of a relation this vocabulary does not have
            self._synonyms[normalize_text(phrase)] = self._index[t]
        self._fillers = set(fillers)
        self._cache: dict[str, int | None] = {}

    @property
    def names(self) -> list[str]:
        """Every edge type's name, by index: the relations, then the catch-all."""
        return [*self.relations, self.catch_all]

    @property
    def num_types(self) -> int:
        return len(self.relations) + 1

    @property
    def catch_all_index(self) -> int:
        return len(self.relations)

    def lookup(self, predicate: str) -> int | None:
        """The relation index of ``predicate``, or None when it is unknown."""
        if predicate not in self._cache:
            self._cache[predicate] = self._lookup(normalize_text(predicate))
        return self._cache[predicate]

    def _lookup(self, text: str) -> int | None:
        words = text.split()
        while True:
            phrase = " ".join(words)
            if phrase in self._index:
                return self._index[phrase]
            if phrase in self._synonyms:
                return self._synonyms[phrase]
            if len(words) > 1 and words[0] in self._fillers:
                words = words[1:]
                continue
            return None

    def index(self, predicate: str) -> int:
        found = self.lookup(predicate)
        return self.catch_all_index if found is None else found
