"""Config of the ``caption`` stage: ``[stages.caption]`` plus one sub-table per backend.

.. code-block:: toml

    [stages.caption]
    backend = "heuristic"            # or "transformers", "openai"

    [stages.caption.transformers]
    model = "Qwen/Qwen2.5-VL-3B-Instruct"
    batch_size = 4

    [stages.caption.openai]
    base_url = "http://localhost:8000/v1"

    [stages.caption.vllm]            # vLLM through ray.data.llm (GPU cluster)
    model = "Qwen/Qwen2.5-VL-3B-Instruct"
    engine_kwargs = { max_model_len = 8192 }

Every sub-table is validated (a misspelt key is an error even in a backend
that is not selected), but only the selected backend's table is part of the
resolved config, so only it enters the entry key: editing the ``openai``
table does not recompute captions made by the heuristic backend.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator

from pipeline.stage import StageConfig, unkeyed
from stages.llm_client.batch_config import LLMBatchConfig
from stages.llm_client.hf import HFModelConfig
from stages.llm_client.openai_settings import OpenAIEndpointConfig
from stages.llm_client.ray_vllm import VLLMEngineConfig
from stages.llm_client.selection import BackendSpec

DEFAULT_VLM = "Qwen/Qwen2.5-VL-3B-Instruct"

DEFAULT_PROMPT = (
    "Describe this robot camera image for a scene graph. Name every distinct object you can see together with "
    "its colour, and say where objects are relative to each other, one short sentence per relation, for "
    "example: 'a red chair is left of an orange table.', 'a lime plant is on an orange table.', "
    "'a blue car is in front of a green tree.', 'a white cup is on a brown table in the kitchen.' Use only "
    "these relations: left of, right of, in front of, behind, next to, on, near, in (inside a room, area or "
    "piece of furniture), part of. Answer with the sentences only."
)


class PaletteEntry(StageConfig):
    colour: str = Field(min_length=1, description="Colour word used in captions, e.g. 'red', 'spring green'.")
    hue_deg: float = Field(ge=0.0, lt=360.0, description="Hue of the category colour (HSV, degrees).")
    supports: bool = Field(
        False, description="Things can stand on it (tables, shelves): only these are said to carry another region."
    )


# The simulator's category colours (see sim/catalog.py), written out so the
# captioner depends on no simulator code and a project can swap in its own.
DEFAULT_PALETTE: dict[str, dict[str, Any]] = {
    "chair": {"colour": "red", "hue_deg": 0},
    "table": {"colour": "orange", "hue_deg": 30, "supports": True},
    "lamp": {"colour": "yellow", "hue_deg": 60},
    "plant": {"colour": "lime", "hue_deg": 90},
    "tree": {"colour": "green", "hue_deg": 120},
    "bench": {"colour": "spring green", "hue_deg": 150},
    "bin": {"colour": "cyan", "hue_deg": 180},
    "shelf": {"colour": "azure", "hue_deg": 210, "supports": True},
    "car": {"colour": "blue", "hue_deg": 240},
    "sofa": {"colour": "violet", "hue_deg": 270},
    "door": {"colour": "magenta", "hue_deg": 300},
    "crate": {"colour": "rose", "hue_deg": 330, "supports": True},
}


class RoomEntry(StageConfig):
    area: str = Field(min_length=1, description="The building or outdoor area this room type is part of.")
    floor_hue_deg: float = Field(ge=0.0, lt=360.0, description="Hue of its floor (HSV, degrees).")


# The simulator's room types (see sim/catalog.py ROOM_TYPES), written out for
# the same reason as the palette.
DEFAULT_ROOMS: dict[str, dict[str, Any]] = {
    "office": {"area": "office building", "floor_hue_deg": 0},
    "meeting room": {"area": "office building", "floor_hue_deg": 15},
    "copy room": {"area": "office building", "floor_hue_deg": 30},
    "lobby": {"area": "office building", "floor_hue_deg": 45},
    "kitchenette": {"area": "office building", "floor_hue_deg": 60},
    "server room": {"area": "office building", "floor_hue_deg": 75},
    "lawn": {"area": "park", "floor_hue_deg": 90},
    "path": {"area": "park", "floor_hue_deg": 105},
    "storage hall": {"area": "warehouse", "floor_hue_deg": 120},
    "loading bay": {"area": "warehouse", "floor_hue_deg": 135},
    "picking area": {"area": "warehouse", "floor_hue_deg": 150},
    "road": {"area": "city block", "floor_hue_deg": 165},
    "sidewalk": {"area": "city block", "floor_hue_deg": 180},
    "plaza": {"area": "city block", "floor_hue_deg": 195},
    "living room": {"area": "house", "floor_hue_deg": 210},
    "kitchen": {"area": "house", "floor_hue_deg": 225},
    "bedroom": {"area": "house", "floor_hue_deg": 240},
    "hallway": {"area": "house", "floor_hue_deg": 255},
    "study": {"area": "house", "floor_hue_deg": 270},
    "bathroom": {"area": "house", "floor_hue_deg": 285},
}

SceneStructure = Literal["auto", "hierarchical", "flat"]


class HeuristicCaptionConfig(StageConfig):
    """The OpenCV describer: saturated regions, named by the palette, related by geometry."""

    palette: dict[str, PaletteEntry] | None = Field(
        None,
        description="Category name -> {colour, hue_deg}. Regions within hue_tolerance_deg of an entry are "
        "named after it; other saturated regions become '<colour> object'. None = the simulator's palette, "
        "used on the simulator's recordings only (see footage); a palette set here names regions in every frame.",
    )
    footage: Literal["auto", "simulator", "other"] = Field(
        "auto",
        description="'simulator': name regions through the palette and describe floor, wall and sky, as the "
        "simulator renders them; 'other': colour regions as '<colour> object' with image-plane relations only "
        "(left of, right of, next to), no palette, no background; 'auto': 'simulator' for recordings with the "
        "simulator's platform metadata or when a palette is set, else 'other'.",
    )
    hue_tolerance_deg: float = Field(12.0, gt=0.0, le=60.0)
    min_saturation: float = Field(0.6, gt=0.0, le=1.0, description="HSV saturation (0..1) a pixel needs to count.")
    min_value: float = Field(0.1, ge=0.0, le=1.0, description="HSV value (0..1) a pixel needs (dark hue is noise).")
    min_area_fraction: float = Field(
        2.5e-4, gt=0.0, lt=0.5, description="Smallest region, as a fraction of the image (2.5e-4 = 5 px at 160x120)."
    )
    fringe_width_px: int = Field(
        2,
        ge=0,
        le=16,
        description="Regions at most this thin that touch another coloured region are colour fringes "
        "(JPEG chroma blur between two objects), not objects.",
    )
    max_objects: int = Field(6, ge=1, le=64, description="Largest regions described per frame.")
    analysis_max_side: int = Field(
        320, ge=32, le=4096, description="Larger images are shrunk to this longest side before analysis."
    )
    describe_background: bool = Field(True, description="Add 'the view shows a wall and the floor.' etc.")
    rooms: dict[str, RoomEntry] | None = Field(
        None,
        description="Room type -> {area, floor_hue_deg}: the floor in the bottom band of the image names the "
        "room the robot is in and its area. None = the simulator's room types (simulator footage only).",
    )
    room_hue_tolerance_deg: float = Field(6.0, gt=0.0, le=30.0, description="Floor hue within this of an entry names the room.")
    floor_saturation: tuple[float, float] = Field(
        (0.18, 0.45), description="HSV saturation range (0..1) of the pixels read as floor (walls and ceilings stay below it)."
    )
    floor_min_fraction: float = Field(
        0.3, gt=0.0, le=1.0, description="Share of the bottom band that must be floor pixels before a room is named."
    )
    scene_structure: SceneStructure = Field(
        "auto",
        description="'hierarchical': state containment (objects on furniture, furniture in the room, the room part "
        "of its area); 'flat': the same scene without containment (on becomes next to, no room or area); 'auto': "
        "what the simulator recording's metadata says (hierarchical when it says nothing).",
    )
    @field_validator("floor_saturation")
    @classmethod
    def _floor_saturation(cls, value: tuple[float, float]) -> tuple[float, float]:
        lo, hi = value
        if not 0.0 <= lo < hi <= 1.0:
            raise ValueError(f"floor_saturation {list(value)}: need 0 <= low < high <= 1")
        return value

    @field_validator("palette")
    @classmethod
    def _palette(cls, value: dict[str, PaletteEntry] | None) -> dict[str, PaletteEntry] | None:
        for name in value or {}:
            if not name.strip() or name != name.strip().lower():
                raise ValueError(f"palette category {name!r}: use a lower-case noun, e.g. 'chair'")
        return value


    def categories(self) -> dict[str, PaletteEntry]:
        """The palette that names regions ({} on footage from elsewhere)."""
        if self.footage == "other":
            return {}
        if self.palette is not None:
            return self.palette
        return {k: PaletteEntry(**v) for k, v in DEFAULT_PALETTE.items()}

    def room_types(self) -> dict[str, RoomEntry]:
        """The room table that names floors ({} on footage from elsewhere)."""
        if self.footage == "other":
            return {}
        if self.rooms is not None:
            return self.rooms
        return {k: RoomEntry(**v) for k, v in DEFAULT_ROOMS.items()}

    def for_footage(self, simulator: bool, structure: str | None = None) -> HeuristicCaptionConfig:
        """This config with 'auto' decided for one recording (simulator: it carries the simulator's metadata;
        ``structure``: the scene structure that metadata names, if any)."""
        update: dict[str, Any] = {}
        if self.footage == "auto":
            palette_mode = simulator or self.palette is not None
            update["footage"] = "simulator" if palette_mode else "other"
        if self.scene_structure == "auto":
            update["scene_structure"] = "flat" if structure == "flat" else "hierarchical"
        return self.model_copy(update=update) if update else self


class HFCaptionConfig(HFModelConfig):
    model: str = Field(DEFAULT_VLM, description="Image-text-to-text model: hub id or local folder.")
    prompt: str = Field(DEFAULT_PROMPT, min_length=1)
    max_new_tokens: int = Field(128, ge=1, le=32768)
    batch_size: int = unkeyed(4, ge=1, le=4096, description="Images per generate() call.")


class OpenAICaptionConfig(OpenAIEndpointConfig):
    model: str = Field(DEFAULT_VLM, description="Model name as the server knows it.")
    prompt: str = Field(DEFAULT_PROMPT, min_length=1)
    max_tokens: int = Field(128, ge=1, le=32768)


class VLLMCaptionConfig(VLLMEngineConfig):
    """vLLM engines inside Ray Data (``ray.data.llm``); needs ``ray[data,llm]`` and GPUs."""

    model: str = Field(DEFAULT_VLM, description="Image-text-to-text model: hub id or local folder.")
    prompt: str = Field(DEFAULT_PROMPT, min_length=1)
    max_tokens: int = Field(128, ge=1, le=32768)


#: the caption backends, one row each; a new backend is its module (settings class, backend class) plus a row here
CAPTION_BACKENDS: tuple[BackendSpec, ...] = (
    BackendSpec(
        "heuristic", HeuristicCaptionConfig, "stages.caption.backends.heuristic:HeuristicCaptioner",
        per_recording="stages.caption.backends.heuristic:decide_footage", note="offline default",
    ),
    BackendSpec("transformers", HFCaptionConfig, "stages.caption.backends.hf:HFCaptioner", keyed_model=True),
    BackendSpec("openai", OpenAICaptionConfig, "stages.caption.backends.openai_compat:OpenAICaptioner"),
    BackendSpec(
        "vllm", VLLMCaptionConfig, "stages.caption.backends.vllm:VLLMCaptioner", keyed_model=True, distributed=False,
        note="vLLM via ray.data.llm",
    ),
)  # fmt: skip

#: ``[stages.caption]``: the shared LLM-batch settings, ``backend`` and one table per row of CAPTION_BACKENDS
CaptionConfig = LLMBatchConfig.with_backends("CaptionConfig", __name__, CAPTION_BACKENDS, "heuristic")
