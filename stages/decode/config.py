"""Config of the ``decode`` stage.

Every field changes the rows decode writes, so every field is part of the
entry key; nothing here is a pure performance knob except where noted (those
are flagged because they change pixels slightly, which is why they are keys).
The one exception, ``hdf5_read_timeout_s``, is unkeyed: it only decides when a
read is given up.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, field_validator, model_validator

from pipeline.stage import StageConfig, unkeyed


def _parse_aspect(value: object) -> object:
    """Accept ``4/3``, ``1.3333`` or the string ``"4:3"`` for an aspect ratio."""
    if isinstance(value, str):
        text = value.strip()
        for sep in (":", "/"):
            if sep in text:
                left, _, right = text.partition(sep)
                try:
                    w, h = float(left), float(right)
                except ValueError:
                    raise ValueError(f"crop_aspect {value!r}: write it as W:H, e.g. '4:3'") from None
                if w <= 0 or h <= 0:
                    raise ValueError(f"crop_aspect {value!r}: both sides must be positive")
                return w / h
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"crop_aspect {value!r}: write it as W:H (e.g. '4:3') or a number") from None
    return value


class LeRobotDecodeConfig(StageConfig):
    """Which features of a LeRobot dataset are the camera and the planar pose."""

    camera_key: str | None = Field(
        None,
        description="The camera feature (an 'image' or 'video' feature of meta/info.json, e.g. "
        "'observation.images.front'); None = the only camera feature of the dataset.",
    )
    state_key: str = Field(
        "observation.state", description="The vector feature that holds the robot's planar pose."
    )
    pose: list[str | int] = Field(
        ["x", "y", "yaw"],
        min_length=3,
        max_length=3,
        description="Which entries of state_key are x (m), y (m) and yaw (rad): names from the feature's "
        "'names' in meta/info.json, or 0-based indices into the vector.",
    )

    @field_validator("camera_key", "state_key")
    @classmethod
    def _key(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("a feature key cannot be empty; leave camera_key unset to detect the camera")
        return value


class DecodeConfig(StageConfig):
    """How a recording becomes rows of the frames artifact."""

    # --- which reader ------------------------------------------------------
    format: str = Field(
        "auto",
        description="Reader to use: a name in stages.decode.sources.FORMATS (mcap, rosbag, lerobot, processed, "
        "recon), or 'auto', which looks at the file's magic bytes / folder layout.",
    )
    image_topic: str | None = Field(None, description="Image topic; None = the only image topic in the recording.")
    pose_topic: str | None = Field(None, description="Pose topic; None = the only pose topic in the recording.")
    timestamp_source: Literal["log", "header"] = Field(
        "log",
        description="'log' = the time the message was recorded (bag/MCAP log time, as NoMaD does); "
        "'header' = the message's header.stamp.",
    )

    # --- sampling and pose pairing ----------------------------------------
    rate_hz: float | None = Field(
        4.0, gt=0, le=1000, description="Frames kept per second; None keeps every image."
    )
    pose_pairing: Literal["auto", "nearest", "interpolate"] = Field(
        "auto",
        description="Pose of a kept image: the nearest pose in time, or linear interpolation between the poses "
        "either side; 'auto' interpolates when poses are sparse (median interval above sparse_pose_interval_s).",
    )
    sparse_pose_interval_s: float = Field(
        0.015,
        gt=0,
        le=60,
        description="With pose_pairing = 'auto', poses further apart than this (median) are interpolated: "
        "at 20 Hz odometry the nearest pose can be 25 ms away from the image (benchmarks/bench_pose_pairing.py).",
    )
    max_pose_gap_s: float = Field(
        0.1, gt=0, le=60, description="Images with no pose this close in time are dropped (and counted)."
    )
    processed_rate_hz: float = Field(
        4.0,
        gt=0,
        le=1000,
        description="Frame rate of already-sampled formats (processed folders, RECON HDF5), "
        "used to give their frames timestamps (LeRobot datasets carry their own).",
    )

    # --- trajectories -----------------------------------------------------
    trajectory_split: Literal["auto", "motion", "none"] = Field(
        "auto",
        description="'motion' cuts where the robot stops or moves backwards (NoMaD's rule); "
        "'none' keeps time gaps and folder boundaries only; 'auto' = motion except for "
        "processed folders and LeRobot datasets, which are already cut into trajectories (folders, episodes).",
    )
    stop_speed_mps: float = Field(
        0.01,
        ge=0,
        le=10,
        description="A step whose forward progress is below this speed times the step time "
        "(and at least 1e-5 m, NoMaD's threshold) counts as stopped/backwards.",
    )
    min_trajectory_frames: int = Field(2, ge=1, le=100_000, description="Shorter trajectories are dropped (counted).")
    segment_frames: int | Literal["auto", "off"] = Field(
        "auto",
        description="Cut trajectories into segments of this many frames before the train/test split; 'auto' = "
        "only when a recording has fewer trajectories than one split block (so one long trajectory still gives "
        "both splits), into segments of at least min_segment_frames; 'off' = never.",
    )
    min_segment_frames: int = Field(
        32, ge=2, le=100_000, description="Shortest segment segment_frames = 'auto' makes."
    )

    @field_validator("segment_frames")
    @classmethod
    def _segment(cls, value: int | str) -> int | str:
        if isinstance(value, int) and value < 2:
            raise ValueError("segment_frames must be at least 2 frames (or 'auto' / 'off')")
        return value
    max_frame_gap_s: float | None = Field(
        None,
        gt=0,
        description="Cut a trajectory where consecutive kept frames are further apart than this; "
        "None = 1.5 sampling periods.",
    )
    pose_jump_m: float = Field(
        0.5,
        gt=0,
        le=1000,
        description="Cut a trajectory where the pose moves further than this between two consecutive frames and "
        "more than pose_jump_factor times the median of the 8 steps around it: a localiser's jump (a "
        "relocalisation, a reset odometry), not motion; the labels across it would be the jump (counted).",
    )
    pose_jump_factor: float = Field(
        5.0, ge=1, le=1e6, description="See pose_jump_m; a large value turns the jump cut off."
    )

    # --- images -----------------------------------------------------------
    crop_aspect: float | None = Field(
        4.0 / 3.0,
        description="Centre-crop to this width/height ratio before resizing ('4:3' accepted); None = no crop.",
    )
    image_width: int = Field(160, ge=8, le=8192)
    image_height: int = Field(120, ge=8, le=8192)
    jpeg_quality: int = Field(90, ge=1, le=100)
    jpeg_passthrough: bool = Field(
        True,
        description="Keep a source JPEG's bytes unchanged when no crop or resize is needed "
        "(avoids a second lossy encode).",
    )
    fast_jpeg_downscale: bool = Field(
        True,
        description="Let libjpeg decode JPEGs at 1/2, 1/4 or 1/8 scale when the output is that much "
        "smaller (several times faster; pixels differ slightly from a full decode + area resize).",
    )
    max_image_megapixels: float = Field(
        64.0,
        gt=0,
        le=4096,
        description="Images whose header declares more pixels (millions) are skipped unread, counted "
        "(images_too_large) and warned about: a 65500x65500 JPEG header in a few KB would otherwise take minutes and GBs.",
    )

    # --- poses ------------------------------------------------------------
    yaw_offset: float = Field(0.0, description="Radians added to every yaw (per-robot camera/odometry offset).")
    pose_frame: Literal["base", "optical", "extrinsic"] = Field(
        "base",
        description="Convention of the recorded poses: 'base' = the robot base (REP-103: x forward, z up); "
        "'optical' = a camera optical frame (z forward, x right, y down) in a world of the same convention, "
        "as visual SLAM writes them; 'extrinsic' = a sensor mounted on the base at decode.extrinsic, or at the "
        "transform the recording's /tf_static holds from base_frame to the pose's frame.",
    )
    extrinsic: list[list[float]] | None = Field(
        None,
        description="With pose_frame = 'extrinsic': the 4x4 pose of the posed sensor frame in the base frame "
        "(row major, as /tf_static's base_frame -> sensor transform); None = read it from /tf_static.",
    )
    base_frame: str = Field("base_link", description="The robot's base frame in /tf_static.")
    pose_child_frame: str | None = Field(
        None,
        description="The frame the poses describe, for /tf_static; None = the first pose message's child_frame_id.",
    )
    motion_check: Literal["error", "warn", "off"] = Field(
        "error",
        description="What to do when the decoded motion is implausible for a ground robot (mostly vertical, "
        "or mostly sideways/backwards): stop with the setting to change, warn, or nothing.",
    )

    # --- train/test split --------------------------------------------------
    split_train_ratio: float = Field(0.6, ge=0.0, le=1.0)
    split_seed: int = Field(0, ge=0, lt=2**63)

    # --- HDF5 (RECON) layout -----------------------------------------------
    hdf5_image_key: str = "images/rgb_left"
    hdf5_position_key: str = "jackal/position"
    hdf5_yaw_key: str = "jackal/yaw"
    hdf5_read_timeout_s: float = unkeyed(
        60.0,
        gt=0,
        le=3600,
        description="Seconds one HDF5 read (opening the file, the pose datasets, one image element) may take; "
        "libhdf5 can loop forever on a damaged file, so a read that takes longer stops decode with exit 3.",
    )

    # --- LeRobot dataset features --------------------------------------------
    lerobot: LeRobotDecodeConfig = Field(default_factory=LeRobotDecodeConfig)

    @field_validator("format")
    @classmethod
    def _known_format(cls, value: str) -> str:
        # the format table imports this module (readers take a DecodeConfig), hence the late import
        from stages.decode.sources import FORMATS

        if value != "auto" and value not in FORMATS:
            raise ValueError(f"unknown format {value!r}; choose 'auto' or one of: {', '.join(FORMATS)}")
        return value

    @field_validator("crop_aspect", mode="before")
    @classmethod
    def _aspect(cls, value: object) -> object:
        return _parse_aspect(value)

    @field_validator("crop_aspect")
    @classmethod
    def _aspect_range(cls, value: float | None) -> float | None:
        if value is not None and not (0.05 <= value <= 20.0 and math.isfinite(value)):
            raise ValueError(f"crop_aspect {value} is not a sensible width/height ratio (0.05..20)")
        return value

    @field_validator("yaw_offset")
    @classmethod
    def _finite_yaw(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("yaw_offset must be a finite number of radians")
        return value

    @field_validator("image_topic", "pose_topic")
    @classmethod
    def _topic(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("a topic name cannot be empty; leave it unset to detect the topic")
        return value

    @field_validator("extrinsic")
    @classmethod
    def _rigid(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is not None:
            from stages.decode.pose_frames import check_rigid

            problem = check_rigid(value, "extrinsic")  # type: ignore[arg-type]
            if problem:
                raise ValueError(problem)
        return value

    @model_validator(mode="after")
    def _gap(self) -> DecodeConfig:
        if self.max_frame_gap_s is not None and self.rate_hz is not None and self.max_frame_gap_s < 1.0 / self.rate_hz:
            raise ValueError(
                f"max_frame_gap_s={self.max_frame_gap_s} is shorter than one sampling period "
                f"(1/rate_hz = {1.0 / self.rate_hz:.3f} s): every trajectory would be cut after one frame"
            )
        return self

    @model_validator(mode="after")
    def _segments_keep_the_minimum(self) -> DecodeConfig:
        # segments are cut after short trajectories are dropped, so a segment shorter than
        # min_trajectory_frames would be kept though the setting says no trajectory is that short
        if isinstance(self.segment_frames, int) and self.segment_frames < self.min_trajectory_frames:
            raise ValueError(
                f"segment_frames={self.segment_frames} is below min_trajectory_frames={self.min_trajectory_frames}: "
                "segments would be shorter than the shortest trajectory kept; raise segment_frames or lower "
                "min_trajectory_frames"
            )
        if self.segment_frames == "auto" and self.min_segment_frames < self.min_trajectory_frames:
            raise ValueError(
                f"min_segment_frames={self.min_segment_frames} is below min_trajectory_frames={self.min_trajectory_frames}: "
                "segment_frames = 'auto' could cut segments shorter than the shortest trajectory kept; raise "
                "min_segment_frames or lower min_trajectory_frames"
            )
        return self

    def motion_split_for(self, fmt: str) -> bool:
        """Whether trajectories are cut where the robot stops or reverses, for reader ``fmt``."""
        if self.trajectory_split == "auto":
            return fmt not in ("processed", "lerobot")
        return self.trajectory_split == "motion"
