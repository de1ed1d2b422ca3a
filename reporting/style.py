"""How every report figure looks: print sizes, fonts, colours and the file formats written.

Sizes are the printed widths of a two-column paper, so a figure dropped into
LaTeX at ``\\textwidth`` (or ``\\columnwidth``) keeps its fonts at the sizes
set here, never below :data:`MIN_FONT_PT`. The PNGs are rendered at
:data:`PNG_DPI`, which puts a full-width figure at about the width of the
HTML report's column.

Colours: the Okabe-Ito palette (Okabe & Ito 2008, "Color Universal Design"),
which stays distinguishable under the common colour-vision deficiencies,
without its yellow (#F0E442, contrast 1.3:1 on white) and with its orange
and sky blue darkened by 15 % (lightness only, hue kept) so that every colour
reaches :data:`MIN_CONTRAST` against the white background: WCAG 2.1's
threshold for graphical objects (success criterion 1.4.11, non-text
contrast). Series that need more colours than the palette holds cycle it
with a different marker, so colour is never the only cue.
"""

from __future__ import annotations

from typing import Any

#: text width of a two-column paper (IEEE 7.16 in, ACM 7.0 in) and one column
TEXT_WIDTH_IN = 7.0
COLUMN_WIDTH_IN = 3.4
PNG_DPI = 150

FONT_PT = 8.0
SMALL_PT = 7.0  #: ticks and legends
TITLE_PT = 9.0
MIN_FONT_PT = 7.0

#: WCAG 2.1 SC 1.4.11: graphical objects need 3:1 against adjacent colours (here: white)
MIN_CONTRAST = 3.0
BACKGROUND = "#FFFFFF"

#: scene and method colours, in the order they are handed out (contrast on white in the comment)
PALETTE: tuple[str, ...] = (
    "#0072B2",  # blue 5.2
    "#D55E00",  # vermillion 3.9
    "#009E73",  # bluish green 3.4
    "#CC79A7",  # reddish purple 3.1
    "#000000",  # black 21
    "#C48700",  # orange #E69F00 darkened 15 %, 3.1
    "#4999C6",  # sky blue #56B4E9 darkened 15 %, 3.2
    "#666666",  # grey 5.7
)
MARKERS: tuple[str, ...] = ("o", "s", "^", "D", "v", "P", "X", "*")

#: formats ``write_report`` can draw; PNG always, because the report's pages show it
FIGURE_FORMATS: tuple[str, ...] = ("png", "svg", "pdf")
DEFAULT_FIGURE_FORMATS: tuple[str, ...] = ("png", "svg")


def colour(k: int) -> str:
    return PALETTE[k % len(PALETTE)]


def marker(k: int) -> str:
    # a new marker each time the colours wrap around, so (colour, marker) stays unique
    return MARKERS[(k + k // len(PALETTE)) % len(MARKERS)]


def rc_params() -> dict[str, Any]:
    """matplotlib settings for every report figure (applied with ``matplotlib.rc_context``)."""
    from cycler import cycler  # matplotlib's own dependency

    return {
        "font.size": FONT_PT,
        "axes.titlesize": TITLE_PT,
        "axes.labelsize": FONT_PT,
        "xtick.labelsize": SMALL_PT,
        "ytick.labelsize": SMALL_PT,
        "legend.fontsize": SMALL_PT,
        "legend.title_fontsize": SMALL_PT,
        "figure.titlesize": TITLE_PT,
        "figure.facecolor": BACKGROUND,
        "axes.facecolor": BACKGROUND,
        "savefig.facecolor": BACKGROUND,
        "axes.prop_cycle": cycler(color=list(PALETTE)),
        "lines.linewidth": 1.3,
        "lines.markersize": 3.5,
        "grid.alpha": 0.3,
        # constrained layout places titles, suptitles and legends without overlaps
        "figure.constrained_layout.use": True,
        # SVG text stays text (searchable, editable in Inkscape/Illustrator); PDF embeds TrueType
        "svg.fonttype": "none",
        "pdf.fonttype": 42,
        "svg.hashsalt": "hyperdcm-report",  # fixed SVG element ids instead of random ones
    }


def parse_formats(spec: str) -> tuple[str, ...]:
    """``"png,svg"`` -> ("png", "svg"); PNG is added when missing. Raises ValueError naming a bad one."""
    wanted = [f.strip().lower().lstrip(".") for f in spec.split(",") if f.strip()]
    bad = [f for f in wanted if f not in FIGURE_FORMATS]
    if bad:
        raise ValueError(f"unknown figure format {', '.join(bad)}; choose from {', '.join(FIGURE_FORMATS)}")
    return tuple(f for f in FIGURE_FORMATS if f in wanted or f == "png")
