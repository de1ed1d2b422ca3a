"""What a triple backend is, the rules backend, and the prompt/parse/retry
loop that both LLM backends share."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from stages.triples.config import CAPTION_SLOT, RulesConfig, TriplePrompts
from stages.triples.answer_checks import AnswerChecks
from stages.triples.llm_output import ParseStats, parse_llm_triples, without_thinking
from stages.triples.rules import parse_caption

Triple = tuple[str, str, str]
Message = dict[str, Any]


@dataclass(frozen=True)
class TripleResult:
    triples: list[Triple]
    #: False when the answer could not be read even after the retry
    parsed: bool
    #: False when the backend gave no usable answer (request failed, or only echoes of the prompt): retried on a rerun
    ok: bool = True
    #: True when the answers only repeated the prompt or its placeholders (a failure, ``ok`` False)
    rejected: bool = False
    #: triples beyond max_triples that were dropped (0: none); None when some were dropped but not counted.
    #: Journalled with the row, so a resumed entry counts the answers capped before the interruption too.
    capped: int | None = 0


class TripleBackend(Protocol):
    name: str

    def triples_batch(self, captions: list[str]) -> list[TripleResult]: ...

    def describe_info(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


class RulesBackend:
    name = "rules"

    def __init__(self, config: RulesConfig, max_triples: int) -> None:
        self.cfg = config
        self.max_triples = max_triples
        #: captions that held more than max_triples triples (the rest was dropped)
        self.capped = 0

    def triples_batch(self, captions: list[str]) -> list[TripleResult]:
        keep = self.cfg.keep_modifiers
        out = []
        for c in captions:
            got = parse_caption(c, keep, self.max_triples + 1)  # one more: tells a full caption from a cut one
            cut = len(got) > self.max_triples
            self.capped += cut
            # reading stopped one past the limit, so how many were dropped is not known
            out.append(TripleResult(got[: self.max_triples], True, capped=None if cut else 0))
        return out

    def describe_info(self) -> dict[str, Any]:
        return {"backend": self.name, "model": "sentence-rules", "capped_answers": self.capped}

    def close(self) -> None:
        pass


Complete = Callable[[list[list[Message]]], list[str | None]]


class LLMExtractor:
    """Prompt an LLM with each caption, parse the answers, ask once more
    (showing the model its answer) for those that do not parse or that
    only repeat the prompt (:mod:`stages.triples.answer_checks`).

    ``prompt`` is the template actually sent (the config's, or it with the
    schema appended); ``strict()`` says whether answers must be JSON (a
    schema was sent and the server took it)."""

    def __init__(
        self,
        prompts: TriplePrompts,
        complete: Complete,
        max_triples: int,
        prompt: str | None = None,
        strict: Callable[[], bool] = lambda: False,
    ) -> None:
        self.prompts = prompts
        self.prompt = prompt or prompts.prompt
        self.complete = complete
        self.max_triples = max_triples
        self.strict = strict
        examples = parse_llm_triples(prompts.prompt.replace(CAPTION_SLOT, " ")) or []
        self.checks = AnswerChecks(self.prompt, CAPTION_SLOT, examples)
        self.stats = ParseStats()
        self.retried = 0
        self.unparsed = 0
        self.no_answer = 0
        #: captions whose answers (both turns) only repeated the prompt or its placeholders
        self.rejected = 0
        #: placeholder and echoed-example triples dropped from answers (both turns)
        self.placeholder_triples = 0
        self.echoed_answers = 0
        #: answers with more than max_triples triples, and the triples dropped from them
        self.capped_answers = 0
        self.capped_triples = 0

    def _first(self, caption: str) -> list[Message]:
        return [{"role": "user", "content": self.prompt.replace(CAPTION_SLOT, caption)}]

    def _read(self, caption: str, answer: str) -> tuple[str, list[Triple], int]:
        """("ok" | "unread" | "rejected", triples, triples dropped beyond max_triples)."""
        if self.checks.echoes_prompt(without_thinking(answer)):
            self.echoed_answers += 1
            return "rejected", [], 0
        got = parse_llm_triples(answer, self.stats, strict=self.strict())
        if got is None:
            return "unread", [], 0
        kept, dropped = self.checks.keep(got, caption)
        self.placeholder_triples += dropped
        if got and not kept:
            return "rejected", [], 0
        capped = max(0, len(kept) - self.max_triples)
        if capped:
            self.capped_answers += 1
            self.capped_triples += capped
        return "ok", kept[: self.max_triples], capped

    def triples_batch(self, captions: list[str]) -> list[TripleResult]:
        results: list[TripleResult | None] = [None] * len(captions)
        todo = []
        for i, c in enumerate(captions):
            if c.strip():
                todo.append(i)
            else:
                results[i] = TripleResult([], True)  # nothing to read: no relations, no model call
        convs = [self._first(captions[i]) for i in todo]
        answers = self.complete(convs) if convs else []
        again: list[tuple[int, list[Message]]] = []
        for i, conv, answer in zip(todo, convs, answers):
            if answer is None:
                again.append((i, conv))  # the request failed: the same question once more
                continue
            kind, got, capped = self._read(captions[i], answer)
            if kind == "ok":
                results[i] = TripleResult(got, True, capped=capped)
            else:
                again.append(
                    (i, [*conv, {"role": "assistant", "content": answer}, {"role": "user", "content": self.prompts.retry_prompt}])
                )
        self.retried += len(again)
        answers2 = self.complete([c for _, c in again]) if again else []
        for (i, _), answer in zip(again, answers2):
            if answer is None:
                self.no_answer += 1
                results[i] = TripleResult([], False, ok=False)
                continue
            kind, got, capped = self._read(captions[i], answer)
            if kind == "ok":
                results[i] = TripleResult(got, True, capped=capped)
            elif kind == "rejected":  # a failure, like no answer: never stored as a reading
                self.rejected += 1
                results[i] = TripleResult([], False, ok=False, rejected=True)
            else:
                self.unparsed += 1
                results[i] = TripleResult([], False)
        return [r for r in results if r is not None]

    def info(self) -> dict[str, Any]:
        return {
            "retried": self.retried,
            "unparsed": self.unparsed,
            "no_answer": self.no_answer,
            "rejected": self.rejected,
            "echoed_answers": self.echoed_answers,
            "placeholder_triples": self.placeholder_triples,
            "capped_answers": self.capped_answers,
            "capped_triples": self.capped_triples,
            "unknown_predicates": self.stats.unknown_predicates,
        }
