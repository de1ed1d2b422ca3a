"""What a triple backend is, the rules backend, and the prompt/parse/retry
loop that both LLM backends share."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from stages.triples.config import CAPTION_SLOT, RulesConfig, TriplePrompts
from stages.triples.llm_output import ParseStats, parse_llm_triples
from stages.triples.rules import parse_caption

Triple = tuple[str, str, str]
Message = dict[str, Any]


@dataclass(frozen=True)
class TripleResult:
    triples: list[Triple]
    #: False when the answer could not be read even after the retry
    parsed: bool
    #: False when the backend gave no answer at all (request failed): retried on a rerun
    ok: bool = True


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

    def triples_batch(self, captions: list[str]) -> list[TripleResult]:
        keep = self.cfg.keep_modifiers
        return [TripleResult(parse_caption(c, keep, self.max_triples), True) for c in captions]

    def describe_info(self) -> dict[str, Any]:
        return {"backend": self.name, "model": "sentence-rules"}

    def close(self) -> None:
        pass


Complete = Callable[[list[list[Message]]], list[str | None]]


class LLMExtractor:
    """Prompt an LLM with each caption, parse the answers, ask once more
    (showing the model its unreadable answer) for those that do not parse."""

    def __init__(self, prompts: TriplePrompts, complete: Complete, max_triples: int) -> None:
        self.prompts = prompts
        self.complete = complete
        self.max_triples = max_triples
        self.stats = ParseStats()
        self.retried = 0
        self.unparsed = 0
        self.no_answer = 0

    def _first(self, caption: str) -> list[Message]:
        return [{"role": "user", "content": self.prompts.prompt.replace(CAPTION_SLOT, caption)}]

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
            got = parse_llm_triples(answer, self.stats) if answer is not None else None
            if got is not None:
                results[i] = TripleResult(got[: self.max_triples], True)
            elif answer is None:
                again.append((i, conv))  # the request failed: the same question once more
            else:
                again.append(
                    (i, [*conv, {"role": "assistant", "content": answer}, {"role": "user", "content": self.prompts.retry_prompt}])
                )
        self.retried += len(again)
        answers2 = self.complete([c for _, c in again]) if again else []
        for (i, _), answer in zip(again, answers2):
            got = parse_llm_triples(answer, self.stats) if answer is not None else None
            if got is not None:
                results[i] = TripleResult(got[: self.max_triples], True)
            elif answer is None:
                self.no_answer += 1
                results[i] = TripleResult([], False, ok=False)
            else:
                self.unparsed += 1
                results[i] = TripleResult([], False)
        return [r for r in results if r is not None]

    def info(self) -> dict[str, Any]:
        return {
            "retried": self.retried,
            "unparsed": self.unparsed,
            "no_answer": self.no_answer,
            "unknown_predicates": self.stats.unknown_predicates,
        }
