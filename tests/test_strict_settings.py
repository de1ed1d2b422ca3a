"""Settings refuse booleans wherever a number is expected, also inside lists and tables."""

from __future__ import annotations

from typing import Literal, Optional

import pydantic
import pytest

from pipeline.strict import StrictModel


class Settings(StrictModel):
    rate_hz: float = 1.0
    weights: list[float] = []
    per_scene: dict[str, float] = {}
    segment_frames: int | Literal["auto"] = "auto"
    extrinsic: Optional[list[list[float]]] = None
    enabled: bool = False
    names: list[str] = []


@pytest.mark.parametrize(
    "given",
    [{"rate_hz": True}, {"weights": [1.0, True]}, {"per_scene": {"A": False}}, {"segment_frames": True}, {"extrinsic": [[1.0, False]]}],
)
def test_a_boolean_for_a_number_is_refused_naming_the_field(given: dict) -> None:
    with pytest.raises(pydantic.ValidationError, match=rf"{next(iter(given))}\n.*expected a number, not a boolean"):
        Settings(**given)


def test_numbers_booleans_and_choices_where_they_belong_are_kept() -> None:
    s = Settings(rate_hz=2, weights=[1, 2.5], segment_frames=32, extrinsic=[[1.0]], enabled=True, names=["x"])
    assert (s.rate_hz, s.weights, s.segment_frames, s.extrinsic, s.enabled) == (2.0, [1.0, 2.5], 32, [[1.0]], True)
    assert Settings(segment_frames="auto").segment_frames == "auto"


@pytest.mark.parametrize("given", [{"rate_hz": float("nan")}, {"weights": [1.0, float("inf")]}, {"per_scene": {"A": float("-inf")}}])
def test_a_number_that_is_not_finite_is_refused_naming_the_field(given: dict) -> None:
    # nan slips past every range constraint (all its comparisons are False)
    with pytest.raises(pydantic.ValidationError, match=rf"{next(iter(given))}.*\n.*finite number"):
        Settings(**given)
