"""Whether a model's answer repeats its own prompt (a failure mode of small or base models).

The prompt's instructions are cut into runs of :data:`ECHO_WORDS` consecutive
words; an answer holding any one of them echoes the prompt. A prompt of fewer
words is matched whole (see :data:`SHORT_RUN`). Bracketed spans
and quoted spans of the prompt (examples such as ``[["chair", "left of",
"table"]]`` or ``'a red chair is left of an orange table.'``) and the
slots filled per request are left out, so a correct answer that happens to
equal an example is not an echo. Shared by the caption and triples stages.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

ECHO_WORDS = 8
# examples: bracketed, or quoted (an apostrophe inside a word is not a quote)
_BRACKETED = re.compile(r"\[[^\[\]]*\]|\([^()]*\)|\{[^{}]*\}|\"[^\"]*\"|(?<!\w)'[^']*'(?!\w)")
_WORD = re.compile(r"[a-z0-9']+")


def _words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


def _instructions(prompt: str, slots: Iterable[str]) -> str:
    text = prompt
    for slot in slots:
        text = text.replace(slot, " ")
    while True:  # repeatedly, for nested brackets
        stripped = _BRACKETED.sub(" ", text)
        if stripped == text:
            return text
        text = stripped


#: a prompt of fewer words than ECHO_WORDS ("Describe this image.") has no run to find, so it is matched
#: whole: inside an answer when it has at least this many words, else only as the whole answer (a caption
#: may well start "Caption:" or contain "the image")
SHORT_RUN = 4


def is_short(prompt: str, slots: Iterable[str] = ()) -> bool:
    """Whether ``prompt`` has fewer instruction words than :data:`ECHO_WORDS` (tested whole, see :data:`SHORT_RUN`)."""
    return 0 < len(_words(_instructions(prompt, slots))) < ECHO_WORDS


class PromptEcho:
    """The echo test for one prompt template; build once per backend."""

    def __init__(self, prompt: str, slots: Iterable[str] = ()) -> None:
        words = _words(_instructions(prompt, slots))
        self._width = min(ECHO_WORDS, len(words))
        self._whole = tuple(words) if 0 < len(words) < SHORT_RUN else None
        width = self._width if self._width >= SHORT_RUN else 0
        self._runs = {tuple(words[i : i + width]) for i in range(len(words) - width + 1)} if width else set()

    def __call__(self, answer: str) -> bool:
        words = _words(answer)
        if self._whole is not None:
            return tuple(words) == self._whole
        n = self._width
        return bool(self._runs) and any(tuple(words[i : i + n]) in self._runs for i in range(len(words) - n + 1))
