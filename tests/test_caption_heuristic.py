"""The offline captioner on images whose content we draw: names, relations, background, palette."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np
import pytest

from stages.caption.backends.heuristic import PREDICATES, HeuristicCaptioner
from stages.caption.config import DEFAULT_PALETTE, CaptionConfig, HeuristicCaptionConfig
from stages.triples.rules import parse_caption
from stages.triples.vocab import PREDICATES as VOCAB
from tests.caption_plugin import jpeg

W, H = 160, 120
WALL = (196, 194, 188)
FLOOR = (118, 118, 124)


def rgb(hue: float, s: float = 0.85, v: float = 0.9) -> tuple[int, int, int]:
    r, g, b = colorsys.hsv_to_rgb(hue / 360.0, s, v)
    return (round(r * 255), round(g * 255), round(b * 255))


def canvas(upper: tuple[int, int, int] = WALL) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[: H // 2] = upper
    img[H // 2 :] = FLOOR
    return img


def box(img: np.ndarray, hue: float, x0: int, y0: int, x1: int, y1: int) -> None:
    img[y0 : y1 + 1, x0 : x1 + 1] = rgb(hue)


def caption(img: np.ndarray, **cfg: object) -> str:
    return HeuristicCaptioner(HeuristicCaptionConfig(**cfg)).caption_batch([jpeg(img)])[0]  # type: ignore[arg-type]


def test_default_palette_is_the_simulators_catalog_and_overridable() -> None:
    from sim.catalog import CATEGORIES

    assert {c.name: (c.colour_name, c.hue_deg, c.supports) for c in CATEGORIES} == {
        k: (v["colour"], v["hue_deg"], v.get("supports", False)) for k, v in DEFAULT_PALETTE.items()
    }
    cfg = CaptionConfig.model_validate({"heuristic": {"palette": {"apple": {"colour": "red", "hue_deg": 0}}}})
    assert list(cfg.heuristic.palette) == ["apple"]
    with pytest.raises(ValueError, match="hue_deg"):
        CaptionConfig.model_validate({"heuristic": {"palette": {"apple": {"colour": "red", "hue_deg": 400}}}})
    with pytest.raises(ValueError, match="huee"):
        CaptionConfig.model_validate({"heuristic": {"palette": {"apple": {"colour": "red", "huee": 0}}}})


def test_left_right_on_front_behind_next_to() -> None:
    img = canvas()
    box(img, 0, 8, 50, 48, 105)  # big red chair, left
    box(img, 240, 118, 70, 150, 100)  # blue car, far right
    assert caption(img) == "a blue car is right of a red chair. the view shows a wall and the floor."

    img = canvas()
    box(img, 30, 40, 70, 120, 100)  # orange table
    box(img, 90, 72, 50, 88, 69)  # lime plant standing on its top edge
    assert parse_caption(caption(img)) == [("plant", "on", "table")]

    img = canvas()
    box(img, 210, 40, 10, 120, 80)  # azure shelf
    box(img, 180, 70, 70, 90, 104)  # cyan bin in front of it (lower bottom edge, drawn over it)
    assert "a cyan bin is in front of an azure shelf." in caption(img)

    img = canvas()
    box(img, 120, 60, 10, 100, 70)  # green tree
    box(img, 240, 40, 60, 130, 110)  # bigger blue car in front, hiding the tree's foot
    assert "a green tree is behind a blue car." in caption(img)

    img = canvas()
    box(img, 270, 30, 60, 80, 100)  # violet sofa
    box(img, 150, 84, 70, 110, 100)  # spring green bench beside it, bottoms level
    assert caption(img).startswith("a spring green bench is next to a violet sofa.")


def test_not_supporting_categories_are_behind_not_under() -> None:
    img = canvas()
    box(img, 0, 40, 60, 120, 100)  # red chair (chairs carry nothing)
    box(img, 90, 72, 40, 88, 59)  # lime region just above its top edge
    assert parse_caption(caption(img)) == [("plant", "behind", "chair")]


def test_single_object_background_and_empty_view() -> None:
    img = canvas()
    box(img, 300, 70, 30, 90, 100)
    assert caption(img) == "a magenta door is on the floor. the view shows a wall and the floor."
    sky = canvas(upper=rgb(205, 0.3, 0.92))
    box(sky, 120, 70, 20, 90, 100)
    assert caption(sky) == "a green tree is on the ground. the view shows the sky and the ground."
    assert caption(canvas()) == "no coloured objects are visible. the view shows a wall and the floor."
    assert caption(canvas(), describe_background=False) == "no coloured objects are visible."


def test_palette_names_only_what_it_lists_and_is_honest_otherwise() -> None:
    img = canvas()
    box(img, 0, 8, 50, 48, 105)
    box(img, 240, 118, 70, 150, 100)
    text = caption(img, palette={"apple": {"colour": "red", "hue_deg": 0}})
    assert text == "a blue object is right of a red apple. the view shows a wall and the floor."
    assert parse_caption(text) == [("blue object", "right of", "apple")]


def test_colour_fringe_between_objects_is_not_an_object() -> None:
    img = canvas()
    box(img, 30, 30, 60, 79, 100)  # orange
    box(img, 60, 80, 60, 80, 100)  # a 1-px yellow seam, as JPEG chroma blur leaves between orange and lime
    box(img, 90, 81, 60, 130, 100)  # lime
    png = cv2.imencode(".png", img[..., ::-1])[1].tobytes()  # lossless: the seam is exactly 1 px
    with_filter = HeuristicCaptioner(HeuristicCaptionConfig()).caption_batch([png])[0]
    without = HeuristicCaptioner(HeuristicCaptionConfig(fringe_width_px=0)).caption_batch([png])[0]
    assert "lamp" not in with_filter and "table" in with_filter and "plant" in with_filter
    assert "yellow lamp" in without


def test_deterministic_vocabulary_limits_and_bad_bytes() -> None:
    rng = np.random.default_rng(3)
    images = []
    for _ in range(20):
        img = canvas()
        for _ in range(int(rng.integers(2, 9))):
            x0, y0 = int(rng.integers(0, W - 20)), int(rng.integers(10, H - 20))
            box(img, float(rng.choice(range(0, 360, 30))), x0, y0, x0 + int(rng.integers(6, 30)), y0 + int(rng.integers(6, 40)))
        images.append(jpeg(img))
    cap = HeuristicCaptioner(HeuristicCaptionConfig(max_objects=4))
    first = cap.caption_batch(images)
    assert first == HeuristicCaptioner(HeuristicCaptionConfig(max_objects=4)).caption_batch(images)
    for data, text in zip(images, first):
        d = cap.describe(data)
        assert d is not None and len(d.regions) <= 4 and d.text == text
        assert {p for _, p, _ in d.relations} <= set(PREDICATES) <= set(VOCAB)
        assert parse_caption(text) == list(dict.fromkeys(d.triples()))
    assert cap.caption_batch([b"not an image", b""]) == [None, None]


def test_large_images_are_analysed_at_bounded_size() -> None:
    img = cv2.resize(canvas(), (1280, 960), interpolation=cv2.INTER_NEAREST)
    img[400:900, 100:400] = rgb(0)
    cap = HeuristicCaptioner(HeuristicCaptionConfig())
    assert cap.decode(jpeg(img)).shape[:2] == (240, 320)  # type: ignore[union-attr]
    assert cap.caption_batch([jpeg(img)])[0].startswith("a red chair is on the floor.")


def test_captioner_depends_on_no_simulator_code() -> None:
    import ast
    from pathlib import Path

    import stages.caption.backends.heuristic as h
    import stages.caption.config as c

    for mod in (h, c):
        tree = ast.parse(Path(mod.__file__).read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | {
            a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
        }
        assert not any(m and m.split(".")[0] == "sim" for m in imported), (mod.__name__, imported)
