"""The simulator's user-facing configuration.

One frozen dataclass holds every knob that changes what a recording contains
(and so enters the generation key) plus ``workers``, which only changes how
fast it is made and is therefore left out of the key.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from pipeline.errors import ConfigError

#: How a world's relations are structured (see :func:`sim.layout.build_world`).
SCENE_STRUCTURES: tuple[str, ...] = ("hierarchical", "flat")


@dataclass(frozen=True)
class SimConfig:
    """Dataset generation settings; defaults give the CPU demo data set.

    ``trajectories_per_scene`` counts legs (stop-to-stop drives) per scene,
    spread as evenly as possible over ``recordings_per_scene`` files.
    """

    image_width: int = 160
    image_height: int = 120
    camera_rate_hz: float = 8.0
    odom_rate_hz: float = 20.0
    recordings_per_scene: int = 2
    trajectories_per_scene: int = 14
    leg_min_s: float = 10.0
    leg_max_s: float = 25.0
    stop_s: float = 2.0
    jpeg_quality: int = 90
    odom_noise_xy_per_m: float = 0.0
    odom_noise_yaw_per_m: float = 0.0
    start_time_ns: int = 1_700_000_000 * 10**9
    #: The per-platform yaw offsets (camera mount and odometry frame, see
    #: sim.themes.Platform). Off: every platform drives with a straight camera
    #: and an aligned odometry frame, so scenes differ only in content and
    #: forgetting can no longer come from conflicting action labels.
    yaw_offsets: bool = True
    #: "hierarchical": area > room > furniture > objects, with containment relations in the ground
    #: truth and the recordings' metadata (so the offline captioner states them); "flat": the same
    #: worlds and images, no containment relations (the control).
    scene_structure: str = "hierarchical"
    #: Largest sideways excursion off the planned route, in metres (0: none). Every 4-8 m the
    #: robot swerves 0.5-1 x this far off its route and returns to it over 3 m, so the
    #: recordings hold off-route states whose recorded future leads back (DART-style).
    detour_m: float = 0.0
    #: Parallel processes (0: one per CPU core, at most one per recording).
    workers: int = 0

    def __post_init__(self) -> None:
        problems = []
        if self.image_width < 32 or self.image_height < 32:
            problems.append(f"image size {self.image_width}x{self.image_height} is below 32x32")
        if self.image_width > 1024 or self.image_height > 1024:
            problems.append(f"image size {self.image_width}x{self.image_height} is above 1024x1024")
        if not 0.5 <= self.camera_rate_hz <= 60:
            problems.append(f"camera_rate_hz {self.camera_rate_hz} outside 0.5..60")
        if not 1 <= self.odom_rate_hz <= 200:
            problems.append(f"odom_rate_hz {self.odom_rate_hz} outside 1..200")
        if self.recordings_per_scene < 1:
            problems.append("recordings_per_scene must be >= 1")
        if self.trajectories_per_scene < self.recordings_per_scene:
            problems.append(
                f"trajectories_per_scene ({self.trajectories_per_scene}) must be >= recordings_per_scene "
                f"({self.recordings_per_scene}): every recording holds at least one trajectory"
            )
        if not 0 < self.leg_min_s < self.leg_max_s < math.inf:
            problems.append(f"leg duration range {self.leg_min_s}..{self.leg_max_s} s is empty or unbounded")
        # written as "not >=" so that NaN, which compares false with everything, is refused too
        if not self.stop_s >= 1.5 or not math.isfinite(self.stop_s):
            problems.append(f"stop_s {self.stop_s} is below 1.5 s, too short for the preprocessor to split trajectories")
        if not 10 <= self.jpeg_quality <= 100:
            problems.append(f"jpeg_quality {self.jpeg_quality} outside 10..100")
        if not all(0 <= v < math.inf for v in (self.odom_noise_xy_per_m, self.odom_noise_yaw_per_m)):
            problems.append(f"odometry noise must be finite and >= 0, got {self.odom_noise_xy_per_m}, {self.odom_noise_yaw_per_m}")
        if self.scene_structure not in SCENE_STRUCTURES:
            problems.append(f"scene_structure {self.scene_structure!r}: use one of {', '.join(SCENE_STRUCTURES)}")
        if not 0 <= self.detour_m <= 2.0:
            problems.append(f"detour_m {self.detour_m} outside 0..2 m")
        if self.workers < 0:
            problems.append("workers must be >= 0")
        if not isinstance(self.yaw_offsets, bool):
            problems.append(f"yaw_offsets must be true or false, got {self.yaw_offsets!r}")
        if problems:
            raise ConfigError("sim config: " + "; ".join(problems))

    def legs_for(self, recording: int) -> int:
        """Legs in recording ``recording`` (earlier recordings take the remainder)."""
        base, extra = divmod(self.trajectories_per_scene, self.recordings_per_scene)
        return base + (1 if recording < extra else 0)

    def content_dict(self) -> dict[str, Any]:
        """Every field that changes file content (all but ``workers``); ``detour_m`` only when set.

        Recordings made before detours existed keep their generation keys (and so
        stay up to date), since a detour of 0 changes nothing in them.
        """
        d = asdict(self)
        d.pop("workers")
        if not d["detour_m"]:
            d.pop("detour_m")
        return d

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]
