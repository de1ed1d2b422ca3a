"""Telling an LLM's reading of a caption from an answer that only repeats the question.

A small or misconfigured model often answers with the prompt itself, or with
the prompt's own example (``[["chair", "left of", "table"]]``), or with the
format's field names (``("subject", "predicate", "object")``). The tolerant
parser reads all of these as triples, so they are checked here, against the
prompt that was sent:

* an **echoed prompt**: the answer repeats a run of words of the prompt's
  instructions (:mod:`stages.llm_client.prompt_echo`);
* a **placeholder triple**: its predicate is a field name ("predicate",
  "relation"), or both its entities are field names or fillers ("subject",
  "object", "entity", "..."), or an entity is a one-word relation
  ("on", "near", "behind": ``[["on", "on", "near"]]`` is the format, not a scene);
* an **echoed example**: a triple of the prompt's own example whose two
  entities the caption does not mention.

Placeholder and echoed-example triples are dropped from an answer; an answer
left with none of the triples it had, or that echoes the prompt, is rejected
(the backend asks once more, then the caption counts as failed).
"""

from __future__ import annotations

from collections.abc import Iterable

from stages.llm_client.prompt_echo import PromptEcho
from stages.triples.rules import singular, tokens
from stages.triples.vocab import LLM_ONLY_PHRASES, PREDICATE_PHRASES, PREDICATES

Triple = tuple[str, str, str]

PLACEHOLDER_PREDICATES = frozenset({"predicate", "relation", "relationship", "rel", "pred", "p", "verb", "edge", "r"})
PLACEHOLDER_ENTITIES = frozenset(
    {
        "subject", "object", "entity", "entity1", "entity2", "thing", "item", "noun", "name", "head", "tail",
        "subj", "obj", "s", "o", "x", "y", "a", "b", "...", "…", "none", "null", "n/a", "unknown", "example",
        "object name", "subject name", "source", "target",
    }
)  # fmt: skip


#: one-word relations ("on", "near", "behind"; a longer phrase never survives entity normalisation),
#: never a thing a scene holds
RELATION_WORDS = frozenset({w for w in (*PREDICATES, *PREDICATE_PHRASES, *LLM_ONLY_PHRASES) if " " not in w} | {"to", "of"})


class AnswerChecks:
    """The checks for one prompt template; build once per backend."""

    def __init__(self, prompt: str, caption_slot: str, examples: Iterable[Triple]) -> None:
        self.echoes_prompt = PromptEcho(prompt, (caption_slot,))
        self.examples = frozenset(examples)

    @staticmethod
    def is_placeholder(t: Triple) -> bool:
        s, p, o = t
        return (
            p in PLACEHOLDER_PREDICATES
            or (s in PLACEHOLDER_ENTITIES and o in PLACEHOLDER_ENTITIES)
            or s in RELATION_WORDS
            or o in RELATION_WORDS
        )

    def is_echoed_example(self, t: Triple, caption: str) -> bool:
        if t not in self.examples:
            return False
        said = {singular(w) for w in tokens(caption)}
        return not all(e.split()[-1] in said for e in (t[0], t[2]))

    def keep(self, triples: list[Triple], caption: str) -> tuple[list[Triple], int]:
        """(the triples that are readings of the caption, how many were dropped)."""
        kept = [t for t in triples if not self.is_placeholder(t) and not self.is_echoed_example(t, caption)]
        return kept, len(triples) - len(kept)
