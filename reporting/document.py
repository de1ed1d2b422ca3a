"""The report as a list of blocks, so Markdown and HTML come from one source and never disagree.

Text may use two inline marks, ``**bold**`` and ```code```; both renderers
understand them. Images are paths relative to the report's folder.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Union


@dataclass(frozen=True)
class Heading:
    text: str
    level: int = 2


@dataclass(frozen=True)
class Paragraph:
    text: str


@dataclass(frozen=True)
class Bullets:
    items: list[str]


@dataclass(frozen=True)
class Table:
    header: list[str]
    rows: list[list[str]]
    caption: str = ""
    #: per column "l" or "r"; default: first column left, the rest right
    align: list[str] | None = None


@dataclass(frozen=True)
class Figure:
    path: str  #: relative to the report's folder
    caption: str
    alt: str = ""  #: a short text for the image itself (the caption follows it)
    #: the same figure in other formats (SVG, PDF), relative to the report's folder
    alternates: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Code:
    text: str
    lang: str = ""


@dataclass(frozen=True)
class Details:
    """A collapsible block (``<details>``): long provenance that most readers skip."""

    summary: str
    blocks: list[Block] = field(default_factory=list)


Block = Union[Heading, Paragraph, Bullets, Table, Figure, Code, Details]


@dataclass
class Document:
    title: str
    blocks: list[Block] = field(default_factory=list)

    def add(self, *blocks: Block) -> None:
        self.blocks.extend(blocks)
