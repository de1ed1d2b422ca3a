"""The offline triple extractor: a small parser for spatial sentences.

It reads sentences of the shape ``<noun phrase(s)> <verb> <relation> <noun
phrase(s)>``, which is what the heuristic captioner writes and what most
VLM captions contain:

    "a red chair is left of an orange table."  -> (chair, left of, table)
    "Two lime plants are on the table"          -> (plant, on, table)
    "A lamp stands to the right of the sofa, and a bin is behind it."
                                                -> (lamp, right of, sofa)
    "a red object is next to a blue bin."       -> (red object, next to, bin)
    "a cup is on a table in the kitchen."       -> (cup, on, table), (table, in, kitchen)
    "the kitchen is part of the house."         -> (kitchen, part of, house)

Robust to articles, determiners and numbers, plurals, case and punctuation;
coordinated subjects/objects ("a chair and a lamp are next to a table"),
shared subjects ("... is left of a sofa and behind a bin"), relative
clauses ("... a table that is behind a sofa"), relation synonyms ("to the
left of", "beside", "on top of", "close to") and negation ("is not next to"
gives nothing). Sentences without a relation ("the view shows a wall and
the floor.") give no triple.

Entities are the head noun of the phrase, singular and lower case; colour
and other modifiers are dropped, except for generic heads ("object",
"region", "thing", ...) where they are what identifies the thing ("red
object"). ``keep_modifiers`` keeps them always ("red chair"). Places named
by a compound ("living room", "storage hall", "office building") keep the
word before the head, which is what makes them a kind of place.

Containment ("in", "part of") right after a noun phrase, with no verb or
"and" between, attaches to that noun phrase: in "a cup on a table in the
kitchen" the table is in the kitchen (the cup is, through the table).
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from stages.graph.vocab import fold_accents, word_chars
from stages.triples.vocab import CONTAINMENT, PREDICATE_PHRASES

Triple = tuple[str, str, str]

_TOKEN = re.compile(r"[a-z0-9]+(?:['\-][a-z0-9]+)*|[,;]")
# the same on text of other scripts, once word_chars has made everything else a space
_TOKEN_ANY = re.compile(r"[^\s',;\-]+(?:['\-][^\s',;\-]+)*|[,;]")
_SENTENCE = re.compile(r"[.!?\n]+")

_DETERMINERS = frozenset(
    "a an the this that these those some several many few another each every any both all its their his her "
    "my our your one two three four five six seven eight nine ten eleven twelve multiple various other".split()
)
#: words between a subject and its relation: copulas, verbs of placement, adverbs
_LINKING = frozenset(
    "is are was were be been being am stands stand standing stood sits sit sitting sat lies lie lying rests rest "
    "resting placed located positioned situated set appears appear appearing seems seem visible seen can could "
    "may might found hangs hang hanging leans lean leaning parked sitting also just directly right immediately "
    "slightly partly partially somewhat further far still clearly mostly each kept".split()
)
#: words that start a verb phrase (used to split "B and a lamp is ..." into object + subject)
_VERBS = frozenset(
    "is are was were stands stand sits sit lies lie rests rest appears appear seems seem hangs hang leans lean "
    "stood sat".split()
)
_NEGATIONS = frozenset({"not", "no", "never", "n't", "isn't", "aren't", "isnt", "arent", "nor"})
_COORD = frozenset({"and", "or", ",", "&", "plus"})
_CLAUSE = frozenset({";", "while", "whereas", "but", "where", "although", "though", "whilst"})
_RELATIVE = frozenset({"which", "that", "who"})
_PREPOSITIONS = frozenset(
    "in at with of from within inside outside into under below beneath above over across along around against "
    "toward towards through during for as like".split()
)
_INTRO = (("there", "is"), ("there", "are"), ("we", "see"), ("i", "see"), ("you", "can", "see"), ("we", "can", "see"))
#: heads that say where, not what ("on the left")
_NOT_THINGS = frozenset(
    "left right side top front back bottom middle center centre background foreground distance corner view image "
    "picture scene photo frame camera it they them he she we you i here there this that which one ones other others "
    "each another".split()
)
GENERIC_HEADS = frozenset({"object", "region", "thing", "shape", "item", "blob", "area", "patch", "box", "cylinder"})
#: heads of compound place names: the word before says which kind ("living room", "loading bay")
PLACE_HEADS = frozenset({"room", "hall", "bay", "building", "block", "yard", "lot", "station"})
_RECIPROCAL = (("each", "other"), ("one", "another"))

_IRREGULAR = {
    "people": "person",
    "men": "man",
    "women": "woman",
    "children": "child",
    "feet": "foot",
    "teeth": "tooth",
    "mice": "mouse",
    "geese": "goose",
    "leaves": "leaf",
    "shelves": "shelf",
    "knives": "knife",
    "wolves": "wolf",
    "halves": "half",
    "lives": "life",
    "wives": "wife",
    "loaves": "loaf",
    "buses": "bus",
    "glasses": "glass",
    "boxes": "box",
    "cacti": "cactus",
    "tomatoes": "tomato",
    "potatoes": "potato",
}
_NO_SINGULAR = frozenset({"glass", "grass", "bus", "gas", "lens", "series", "species", "news", "status", "canvas", "cactus", "chassis", "physics", "stairs"})

_PHRASES: list[tuple[tuple[str, ...], str]] = sorted(
    ((tuple(p.split()), canon) for p, canon in PREDICATE_PHRASES.items()), key=lambda x: -len(x[0])
)
_FIRST_WORDS = frozenset(p[0] for p, _ in _PHRASES)


def singular(word: str) -> str:
    """A plural noun's singular, by rule (chairs, benches, shelves, lorries, ...)."""
    if word in _IRREGULAR:
        return _IRREGULAR[word]
    if len(word) <= 3 or word in _NO_SINGULAR or word.endswith(("ss", "us", "is", "ous")):
        return word
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if word.endswith(("ches", "shes", "xes", "zzes", "sses")):
        return word[:-2]
    if word.endswith("s"):
        return word[:-1]
    return word


def tokens(text: str) -> list[str]:
    # accents folded ("façade" is "facade", not "ade"), and words of any script kept ("стул" was dropped)
    text = fold_accents(text).lower().replace("’", "'")
    if text.isascii():
        return _TOKEN.findall(text)
    kept = "".join(ch if ch in "',;-" else w for ch, w in zip(text, word_chars(text)))
    return _TOKEN_ANY.findall(kept)


def entity(words: Sequence[str], keep_modifiers: bool = False) -> str | None:
    """The entity a noun phrase names, or None when it names no thing."""
    ws = [w for w in words if w not in (",", ";")]
    for i, w in enumerate(ws):  # a trailing prepositional phrase is not the head: "a table in the corner"
        if w in _PREPOSITIONS and i > 0:
            ws = ws[:i]
            break
    while ws and (ws[0] in _DETERMINERS or ws[0].isdigit()):
        ws = ws[1:]
    ws = [w[:-2] if w.endswith("'s") else w for w in ws]
    if not ws:
        return None
    head = singular(ws[-1])
    if head in _NOT_THINGS or head in _LINKING or head in _DETERMINERS or head.isdigit():
        return None
    mods = [w for w in ws[:-1] if w not in _DETERMINERS]
    if keep_modifiers or head in GENERIC_HEADS:
        return " ".join([*mods, head])
    if head in PLACE_HEADS and mods:
        return f"{mods[-1]} {head}"
    return head


def _split_list(words: Sequence[str]) -> list[list[str]]:
    """'a chair , a lamp and a bin' -> [[a, chair], [a, lamp], [a, bin]]."""
    out: list[list[str]] = [[]]
    for w in words:
        if w in _COORD:
            if out[-1]:
                out.append([])
        else:
            out[-1].append(w)
    return [p for p in out if p]


def _strip_intro(words: list[str]) -> list[str]:
    for intro in _INTRO:
        if tuple(words[: len(intro)]) == intro:
            return words[len(intro) :]
    return words


def _subjects(words: list[str], keep: bool) -> tuple[list[str], bool]:
    """Entities of a subject region and whether it is negated."""
    ws = list(words)
    while ws and (ws[0] in _COORD or ws[0] in _CLAUSE or ws[0] in _RELATIVE):
        ws = ws[1:]
    negated = False
    while ws and (ws[-1] in _LINKING or ws[-1] in _NEGATIONS or ws[-1] in _RELATIVE):
        negated = negated or ws[-1] in _NEGATIONS
        ws.pop()
    ws = _strip_intro(ws)
    out = []
    for part in _split_list(ws):
        if part[0] in _PREPOSITIONS:  # "in the image, a chair is ..." drops "in the image"
            continue
        e = entity(_strip_intro(part), keep)
        if e is not None:
            out.append(e)
    return out, negated


def _objects(words: list[str], keep: bool) -> list[str]:
    out = []
    for part in _split_list(words):
        e = entity(part, keep)
        if e is not None:
            out.append(e)
    return out


def _split_between(words: list[str]) -> tuple[list[str], list[str] | None, bool]:
    """Tokens between two relations -> (objects of the first, subject tokens
    of the second or None when it shares the first's subject, relative?)."""
    verb = next((i for i, w in enumerate(words) if w in _VERBS), None)
    strong = next((i for i, w in enumerate(words) if w in _CLAUSE), None)
    if verb is None and strong is None:
        return words, None, False
    stop = verb if strong is None else (strong if verb is None else min(verb, strong))
    # the subject starts after the last boundary before the verb
    b = None
    for i in range(stop - 1, -1, -1):
        if words[i] in _COORD or words[i] in _CLAUSE or words[i] in _RELATIVE:
            b = i
            break
    if b is None:
        if stop < len(words) and words[stop] in _CLAUSE:
            return words[:stop], words[stop + 1 :], False
        return words[:stop], [], False
    relative = words[b] in _RELATIVE
    return words[:b], words[b + 1 :], relative


def _object_tail(words: list[str]) -> list[str]:
    """Objects of the last relation in a sentence: up to a clause boundary or verb."""
    for i, w in enumerate(words):
        if w in _CLAUSE or w in _RELATIVE or w in _VERBS:
            # drop a dangling subject before the verb: "b and a lamp is nearby"
            j = i
            if w in _VERBS:
                for k in range(i - 1, -1, -1):
                    if words[k] in _COORD:
                        j = k
                        break
            return words[:j]
    return words


def _match_relations(ws: list[str]) -> list[tuple[int, int, str]]:
    found = []
    i = 0
    n = len(ws)
    while i < n:
        if ws[i] in _FIRST_WORDS:
            for phrase, canon in _PHRASES:
                k = len(phrase)
                if tuple(ws[i : i + k]) == phrase:
                    found.append((i, i + k, canon))
                    i += k
                    break
            else:
                i += 1
        else:
            i += 1
    return found


def _inverted(words: list[str], keep: bool) -> list[str]:
    """Subjects of "on the table , there is a plant": the phrase after 'there is'."""
    for i in range(len(words) - 1):
        if words[i] == "there" and words[i + 1] in ("is", "are"):
            return _objects(_object_tail(words[i + 2 :]), keep)
    return []


def parse_sentence(sentence: str, keep_modifiers: bool = False) -> list[Triple]:
    ws = tokens(sentence)
    rels = _match_relations(ws)
    if not rels:
        return []
    out: list[Triple] = []
    subjects, negated = _subjects(ws[: rels[0][0]], keep_modifiers)
    for r, (_, end, pred) in enumerate(rels):
        last = r == len(rels) - 1
        between = ws[end:] if last else ws[end : rels[r + 1][0]]
        if last:
            obj_words, nxt, relative = _object_tail(between), None, False
        else:
            obj_words, nxt, relative = _split_between(between)
        objects = _objects(obj_words, keep_modifiers)
        if not subjects:
            subjects = _inverted(between, keep_modifiers)
        if not negated:
            if len(obj_words) >= 2 and tuple(obj_words[-2:]) in _RECIPROCAL:
                out.extend((s, pred, o) for i, s in enumerate(subjects) for o in subjects[i + 1 :])
            else:
                out.extend((s, pred, o) for s in subjects for o in objects)
        if last:
            break
        if nxt is None:
            if rels[r + 1][2] in CONTAINMENT and objects and not any(w in _COORD for w in obj_words):
                subjects = objects[-1:]  # "a cup is on a table in the kitchen": the table is in it
            # else "A is left of B and behind C": A is the subject again
            negated = False
            continue
        nxt_subjects, negated = _subjects(nxt, keep_modifiers)
        if not nxt_subjects and (relative or not nxt):  # "... a table that is behind a sofa": the table
            nxt_subjects = objects[-1:]
        subjects = nxt_subjects or subjects
    return out


def parse_caption(caption: str, keep_modifiers: bool = False, max_triples: int = 64) -> list[Triple]:
    """All triples of a caption, deduplicated in order of appearance."""
    seen: set[Triple] = set()
    out: list[Triple] = []
    for sentence in _SENTENCE.split(caption):
        if not sentence.strip():
            continue
        for t in parse_sentence(sentence, keep_modifiers):
            if t not in seen:
                seen.add(t)
                out.append(t)
                if len(out) >= max_triples:
                    return out
    return out
