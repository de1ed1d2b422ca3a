"""The offline captioner: coloured regions, their names and their layout, in
plain sentences. Deterministic, no model, a few hundred microseconds a frame.

How a frame is read:

1. JPEG -> BGR -> HSV (full-range hue, 0..255 for 0..360 degrees).
2. A pixel is *coloured* when its saturation and value pass the config
   thresholds; its hue picks a label: the palette entry within
   ``hue_tolerance_deg`` (a named category), else the nearest of twelve
   generic colour names (an honest "red object" on images the palette does
   not describe).
3. Each label's mask is split into 8-connected regions; regions smaller than
   ``min_area_fraction`` of the image are dropped, and so are thin strips
   (at most ``fringe_width_px`` wide) that touch another coloured region:
   JPEG chroma blur between two objects of different hues makes such strips
   of an in-between hue (orange beside lime reads as yellow).
4. The ``max_objects`` largest regions are described; each region after the
   first is related to the nearest larger one by image geometry:

   * ``on``: the other region is of a category that ``supports`` things (or
     an unnamed one), the smaller region's bottom edge rests within its upper
     half, horizontally inside it, and it sticks out above it;
   * ``in front of`` / ``behind``: the regions overlap horizontally; the one
     whose bottom edge is lower in the image stands nearer the camera (true
     for things standing on a floor seen from above the floor);
   * ``next to``: side by side, close together, bottoms level;
   * ``left of`` / ``right of``: otherwise, by centre column.

   A lone region is said to be on the floor (on the ground outdoors) when
   no room is recognised.
5. The upper band of background pixels says sky (bright, low-saturation
   blue) or a wall, which also picks floor vs ground.
6. The bottom band's floor pixels (saturation within ``floor_saturation``,
   below any object's) have a hue; within ``room_hue_tolerance_deg`` of a
   room type's floor it names the room the robot is in and its area.

With ``scene_structure = "hierarchical"`` the caption carries the
containment hierarchy: objects on furniture, the furniture (every region
not standing on another) in the room, the room part of the area. With
"flat" it describes the same regions without containment: no room, no
area, "next to" where the hierarchical caption says "on".

Sentences follow a few fixed patterns that :mod:`stages.triples.rules`
parses exactly:

    "a red chair is left of an orange table."
    "a lime plant is on an orange table in the kitchen."
    "a red chair and an orange table are in the kitchen."
    "the kitchen is part of the house."
    "a red chair is on the floor."
    "the view shows a wall and the floor."
    "no coloured objects are visible."
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.stage import StageReport
from stages.caption.config import HeuristicCaptionConfig

#: generic colour words by hue (degrees), for regions no palette entry claims
GENERIC_COLOURS: tuple[tuple[str, float], ...] = (
    ("red", 0.0),
    ("orange", 30.0),
    ("yellow", 60.0),
    ("lime", 90.0),
    ("green", 120.0),
    ("spring green", 150.0),
    ("cyan", 180.0),
    ("azure", 210.0),
    ("blue", 240.0),
    ("violet", 270.0),
    ("magenta", 300.0),
    ("rose", 330.0),
)
GENERIC_NOUN = "object"
#: predicates this captioner writes (a subset of the triples vocabulary)
PREDICATES: tuple[str, ...] = ("left of", "right of", "in front of", "behind", "next to", "on", "near", "in", "part of")


def article(phrase: str) -> str:
    return "an" if phrase[:1] in "aeiou" else "a"


@dataclass(frozen=True)
class Region:
    noun: str  # category name, or "object" for a generic region
    colour: str
    x0: int
    y0: int
    x1: int  # inclusive
    y1: int  # inclusive
    area: int

    @property
    def entity(self) -> str:
        """What the triples parser calls this region: the category, or '<colour> object'."""
        return self.noun if self.noun != GENERIC_NOUN else f"{self.colour} {GENERIC_NOUN}"

    @property
    def phrase(self) -> str:
        words = f"{self.colour} {self.noun}"
        return f"{article(words)} {words}"

    @property
    def width(self) -> int:
        return self.x1 - self.x0 + 1

    @property
    def height(self) -> int:
        return self.y1 - self.y0 + 1

    @property
    def cx(self) -> float:
        return (self.x0 + self.x1) / 2.0

    @property
    def cy(self) -> float:
        return (self.y0 + self.y1) / 2.0


@dataclass(frozen=True)
class Description:
    regions: tuple[Region, ...]
    #: (subject index, predicate, object index); object index -1 = the floor/ground
    relations: tuple[tuple[int, str, int], ...]
    upper: str  # "the sky" | "a wall" | ""
    lower: str  # "the ground" | "the floor"
    text: str
    room: str = ""  # room type the floor shows ('' none recognised, or a flat caption)
    area: str = ""

    def top_level(self) -> list[int]:
        """Regions standing on no other region: the furniture level, in the room."""
        carried = {s for s, p, o in self.relations if p == "on" and o >= 0}
        return [i for i in range(len(self.regions)) if i not in carried]

    def triples(self) -> list[tuple[str, str, str]]:
        """The (subject, predicate, object) triples the sentences state, in their order."""
        ground = self.lower.split()[-1]
        top = set(self.top_level())
        placed: set[int] = set()
        out = []
        for s, p, o in self.relations:
            out.append((self.regions[s].entity, p, self.regions[o].entity if o >= 0 else ground))
            if self.room and p == "on" and o in top:
                out.append((self.regions[o].entity, "in", self.room))
                placed.add(o)
        if self.room:
            out += [(self.regions[i].entity, "in", self.room) for i in sorted(top - placed)]
            out.append((self.room, "part of", self.area))
        return out


def decide_footage(settings: HeuristicCaptionConfig, frames_info: dict[str, Any], report: StageReport) -> dict[str, Any]:
    """'auto' footage and scene structure decided for one recording from its decode entry's platform metadata."""
    platform = frames_info.get("platform") or {}
    decided = settings.for_footage(bool(platform), platform.get("scene_structure"))
    report.info["footage"] = decided.footage
    report.info["scene_structure"] = decided.scene_structure
    if decided.footage == "other":
        # the reason as it is: the config may say "other" for simulator recordings too (init's real-data template)
        why = (
            "caption.heuristic.footage = \"other\"" if settings.footage == "other"
            else "footage that is not the simulator's (no platform metadata)"
        )
        report.warn(
            f"caption: the heuristic backend describes colour regions only with {why}: no object names, no "
            "depth. For scene graphs of real objects set caption.backend = \"transformers\" or \"openai\" "
            "(a vision-language model)"
        )
    return {"footage": decided.footage, "scene_structure": decided.scene_structure}


class HeuristicCaptioner:
    name = "heuristic"

    def __init__(self, config: HeuristicCaptionConfig) -> None:
        self.cfg = config
        hues = np.arange(256, dtype=np.float64) * (360.0 / 256.0)
        nouns: list[str] = []
        colours: list[str] = []
        supports: list[bool] = []
        lut = np.full(256, -1, dtype=np.int16)
        best = np.full(256, np.inf)
        self.honest = config.footage == "other"  # no palette, no floor/wall/sky, image-plane relations only
        for name, entry in config.categories().items():
            d = np.abs((hues - entry.hue_deg + 180.0) % 360.0 - 180.0)
            take = (d <= config.hue_tolerance_deg) & (d < best)
            lut[take] = len(nouns)
            best[take] = d[take]
            nouns.append(name)
            colours.append(entry.colour)
            supports.append(entry.supports)
        generic_start = len(nouns)
        gd = np.stack([np.abs((hues - h + 180.0) % 360.0 - 180.0) for _, h in GENERIC_COLOURS])
        nearest = np.argmin(gd, axis=0)
        unclaimed = lut < 0
        lut[unclaimed] = generic_start + nearest[unclaimed]
        for cname, _ in GENERIC_COLOURS:
            nouns.append(GENERIC_NOUN)
            colours.append(cname)
            supports.append(True)  # unknown things: geometry alone decides
        self.lut = lut
        self.nouns = nouns
        self.colours = colours
        self.supports = {(n, c): sup for n, c, sup in zip(nouns, colours, supports)}
        self.n_labels = len(nouns)
        self.s_min = int(np.ceil(config.min_saturation * 255))
        self.v_min = int(np.ceil(config.min_value * 255))
        self.hierarchical = not self.honest and config.scene_structure != "flat"
        rooms = config.room_types() if self.hierarchical else {}
        self.room_names = list(rooms)
        self.room_areas = [e.area for e in rooms.values()]
        self.room_hues = np.array([e.floor_hue_deg for e in rooms.values()], dtype=np.float64)
        self.floor_s = (int(np.floor(config.floor_saturation[0] * 255)), int(np.ceil(config.floor_saturation[1] * 255)))

    # ------------------------------------------------------------------ api
    def describe_info(self) -> dict[str, Any]:
        return {"backend": self.name, "model": "opencv-hsv-regions", "categories": sorted(self.cfg.categories())}

    def caption_batch(self, images: list[bytes]) -> list[str | None]:
        out: list[str | None] = []
        for data in images:
            d = self.describe(data)
            out.append(None if d is None else d.text)
        return out

    def close(self) -> None:
        pass

    # ------------------------------------------------------------ analysis
    def decode(self, data: bytes) -> np.ndarray | None:
        import cv2

        if not data:
            return None
        try:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error:
            return None
        if img is None:
            return None
        h, w = img.shape[:2]
        side = max(h, w)
        if side > self.cfg.analysis_max_side:
            f = self.cfg.analysis_max_side / side
            img = cv2.resize(img, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
        return img

    def describe(self, data: bytes) -> Description | None:
        """None when the bytes are not a decodable image."""
        img = self.decode(data)
        if img is None:
            return None
        return self.describe_bgr(img)

    def describe_bgr(self, img: np.ndarray) -> Description:
        import cv2

        H, W = img.shape[:2]
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV_FULL)
        coloured = (hsv[..., 1] >= self.s_min) & (hsv[..., 2] >= self.v_min)
        labels = self.lut[hsv[..., 0]]
        labels[~coloured] = -1
        regions = self._regions(labels, coloured, H, W)
        regions = self._select(regions)
        upper, lower = self._background(hsv, coloured, H)
        room, area = self._room(hsv, coloured, H)
        relations = self._relations(regions, H, W, bool(room))
        d = Description(tuple(regions), tuple(relations), upper, lower, "", room, area)
        return Description(d.regions, d.relations, upper, lower, self._sentences(d), room, area)

    def _room(self, hsv: np.ndarray, coloured: np.ndarray, H: int) -> tuple[str, str]:
        """(room type, area) the floor in the bottom band shows, or ('', '')."""
        if not self.room_names:
            return "", ""
        band = slice(H - max(1, H // 5), H)
        sat = hsv[band][..., 1]
        floor = (~coloured[band]) & (sat >= self.floor_s[0]) & (sat <= self.floor_s[1]) & (hsv[band][..., 2] >= self.v_min)
        if np.count_nonzero(floor) < self.cfg.floor_min_fraction * floor.size:
            return "", ""
        # circular mean: the floor hue may sit on either side of 0 degrees
        a = hsv[band][..., 0][floor].astype(np.float64) * (2.0 * np.pi / 256.0)
        hue = float(np.degrees(np.arctan2(np.sin(a).mean(), np.cos(a).mean()))) % 360.0
        gap = np.abs((self.room_hues - hue + 180.0) % 360.0 - 180.0)
        k = int(np.argmin(gap))
        if gap[k] > self.cfg.room_hue_tolerance_deg:
            return "", ""
        return self.room_names[k], self.room_areas[k]

    def _regions(self, labels: np.ndarray, coloured: np.ndarray, H: int, W: int) -> list[Region]:
        import cv2

        min_px = max(2, int(round(self.cfg.min_area_fraction * H * W)))
        counts = np.bincount(labels[coloured].ravel().astype(np.int64), minlength=self.n_labels)
        fringe = self.cfg.fringe_width_px
        kernel = np.ones((5, 5), np.uint8)
        out: list[Region] = []
        for k in np.nonzero(counts >= min_px)[0]:
            k = int(k)
            mask = (labels == k).astype(np.uint8)
            n, cc, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
            for j in range(1, n):
                x, y, w, h, area = (int(v) for v in stats[j])
                if area < min_px:
                    continue
                if fringe and min(w, h) <= fringe and self._touches_other(labels, cc, j, k, x, y, w, h, kernel):
                    continue
                out.append(Region(self.nouns[k], self.colours[k], x, y, x + w - 1, y + h - 1, area))
        return out

    def _select(self, regions: list[Region]) -> list[Region]:
        """The largest region of each label first (every kind of thing gets
        named), then the remaining regions by size, up to ``max_objects``;
        returned largest first."""
        regions = sorted(regions, key=lambda r: (-r.area, r.x0, r.y0, r.noun, r.colour))
        firsts: list[Region] = []
        rest: list[Region] = []
        seen: set[tuple[str, str]] = set()
        for r in regions:
            (rest if (r.noun, r.colour) in seen else firsts).append(r)
            seen.add((r.noun, r.colour))
        chosen = (firsts + rest)[: self.cfg.max_objects]
        return sorted(chosen, key=lambda r: (-r.area, r.x0, r.y0, r.noun, r.colour))

    @staticmethod
    def _touches_other(
        labels: np.ndarray, cc: np.ndarray, j: int, k: int, x: int, y: int, w: int, h: int, kernel: np.ndarray
    ) -> bool:
        import cv2

        Hh, Ww = labels.shape
        x0, y0, x1, y1 = max(x - 2, 0), max(y - 2, 0), min(x + w + 2, Ww), min(y + h + 2, Hh)
        sub = (cc[y0:y1, x0:x1] == j).astype(np.uint8)
        ring = cv2.dilate(sub, kernel) > sub
        near = labels[y0:y1, x0:x1][ring]
        return int(np.count_nonzero((near >= 0) & (near != k))) >= 2

    @staticmethod
    def _background(hsv: np.ndarray, coloured: np.ndarray, H: int) -> tuple[str, str]:
        band = slice(0, max(1, H // 4))
        bg = ~coloured[band]
        if np.count_nonzero(bg) < 0.1 * bg.size:
            return "a wall", "the floor"
        h = hsv[band][..., 0][bg].astype(np.float32) * (360.0 / 256.0)
        s = hsv[band][..., 1][bg]
        v = hsv[band][..., 2][bg]
        sky = (h >= 170.0) & (h <= 260.0) & (s >= 13) & (v >= 178)
        if np.count_nonzero(sky) >= 0.5 * h.size:
            return "the sky", "the ground"
        return "a wall", "the floor"

    def _rests_on(self, a: Region, b: Region, H: int) -> bool:
        tol = max(1.0, 0.02 * H)
        return (
            self.supports[(b.noun, b.colour)]
            and b.x0 <= a.cx <= b.x1
            and a.width <= 1.1 * b.width
            and a.y0 < b.y0
            and b.y0 - tol <= a.y1 <= b.y0 + 0.5 * b.height
            and a.y1 < b.y1 - tol
        )

    def _relate(self, a: Region, b: Region, ia: int, ib: int, H: int, W: int) -> tuple[int, str, int]:
        overlap = min(a.x1, b.x1) - max(a.x0, b.x0) + 1
        level = 0.04 * H
        if self.honest:  # depth and support need the simulator's floor-standing geometry
            if overlap > 0.3 * min(a.width, b.width):
                return ia, "next to", ib
            return ia, ("left of" if a.cx < b.cx else "right of"), ib
        if self._rests_on(a, b, H):
            return ia, "on", ib
        if self._rests_on(b, a, H):
            return ib, "on", ia
        if overlap > 0.3 * min(a.width, b.width):
            if a.y1 > b.y1 + level:
                return ia, "in front of", ib
            if b.y1 > a.y1 + level:
                return ia, "behind", ib
            return ia, "next to", ib
        gap = max(b.x0 - a.x1, a.x0 - b.x1)
        if gap <= 0.05 * W and abs(a.y1 - b.y1) <= 1.5 * level:
            return ia, "next to", ib
        return ia, ("left of" if a.cx < b.cx else "right of"), ib

    def _relations(self, regions: list[Region], H: int, W: int, in_room: bool) -> list[tuple[int, str, int]]:
        if len(regions) == 1:
            if self.honest or in_room:  # in a room, the lone region is stated 'in' it
                return []
            return [(0, "on" if self.hierarchical else "near", -1)]
        rels = []
        for i in range(1, len(regions)):
            a = regions[i]

            def dist(j: int) -> float:
                b = regions[j]
                return ((a.cx - b.cx) / W) ** 2 + ((a.cy - b.cy) / H) ** 2

            j = min(range(i), key=dist)
            s, p, o = self._relate(a, regions[j], i, j, H, W)
            if p == "on" and not self.hierarchical:  # the flat control states no support
                p = "next to"
            rels.append((s, p, o))
        return rels

    def _sentences(self, d: Description) -> str:
        regions = d.regions
        top = set(d.top_level())
        placed: set[int] = set()
        parts = []
        for s, p, o in d.relations:
            obj = regions[o].phrase if o >= 0 else d.lower
            if d.room and p == "on" and o in top:
                parts.append(f"{regions[s].phrase} is on {obj} in the {d.room}.")
                placed.add(o)
            else:
                parts.append(f"{regions[s].phrase} is {p} {obj}.")
        if self.honest:
            if len(regions) == 1:
                parts.append(f"{regions[0].phrase} is visible.")
            return " ".join(parts) or "no saturated colour regions are visible."
        if d.room:
            rest = [regions[i].phrase for i in sorted(top - placed)]
            if rest:
                subject = rest[0] if len(rest) == 1 else ", ".join(rest[:-1]) + " and " + rest[-1]
                parts.append(f"{subject} {'is' if len(rest) == 1 else 'are'} in the {d.room}.")
            parts.append(f"the {d.room} is part of the {d.area}.")
        if self.cfg.describe_background:
            parts.append(f"the view shows {d.upper} and {d.lower}.")
        if not regions:
            parts.insert(0, "no coloured objects are visible.")
        return " ".join(parts)
