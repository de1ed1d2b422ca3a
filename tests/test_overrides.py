"""--set overrides of the training configs: converted to the fields' types, so one setting names one run."""

from __future__ import annotations

import pytest

from continual.base import ContinualConfig
from pipeline.config import parse_override
from pipeline.errors import ConfigError
from pipeline.keys import content_key
from policies.nomad.config import preset
from training.config import TrainConfig


def _set(text: str) -> tuple[str, dict[str, object]]:
    parts, value = parse_override(text)
    return parts[0], {parts[1]: value}


def test_an_int_for_a_float_field_names_the_same_run_as_the_default() -> None:
    section, change = _set("method.si_lambda=1")
    assert section == "method" and change == {"si_lambda": 1} and type(change["si_lambda"]) is int
    cfg = ContinualConfig().replace(**change)
    typed = ContinualConfig(si_lambda=1.0)
    fields = ("si_lambda", "si_xi")
    assert content_key(cfg.for_method(fields)) == content_key(typed.for_method(fields))
    assert type(cfg.si_lambda) is float
    default = ContinualConfig()
    assert default.replace(**_set(f"method.ewc_lambda={default.ewc_lambda:g}")[1]) == default


def test_values_take_the_declared_types() -> None:
    p = preset("cpu").replace(image_size=[48, 40], conv_channels=[8, 16], lr=1, grad_clip_norm=2, action_min=[-2, -3])
    assert p.image_size == (48, 40) and p.conv_channels == (8, 16)
    assert type(p.lr) is float and p.grad_clip_norm == 2.0 and type(p.grad_clip_norm) is float
    assert p.action_min == (-2.0, -3.0) and all(type(v) is float for v in p.action_min)
    t = TrainConfig().replace(waypoint_spacing={"A": 1}, epochs_per_scene=12.0)
    assert t.waypoint_spacing == {"A": 1.0} and type(t.waypoint_spacing["A"]) is float
    assert t.epochs_per_scene == 12 and type(t.epochs_per_scene) is int


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: ContinualConfig().replace(ewc_lambda="big"), r"--set method\.ewc_lambda='big': expected a number"),
        (lambda: ContinualConfig().replace(clusters=2.5), r"method\.clusters=2\.5: expected a whole number"),
        (lambda: ContinualConfig().replace(ewc_lambda=True), r"method\.ewc_lambda=True: expected a number"),
        (lambda: TrainConfig().replace(waypoint_spacing=0.1), r"train\.waypoint_spacing=0\.1: expected a table"),
        (lambda: preset("cpu").replace(image_size=[32]), r"policy\.image_size=\[32\]: expected a list of 2 values"),
        (lambda: preset("cpu").replace(clip_sample="yes"), r"policy\.clip_sample='yes': expected true or false"),
        (lambda: ContinualConfig().replace(ewc_lamda=1.0), r"unknown method setting\(s\) ewc_lamda; known: .*ewc_lambda"),
        # nan passes every range check (its comparisons are all False), so it is refused as such
        (lambda: preset("cpu").replace(lr=float("nan")), r"policy\.lr=nan: expected a finite number"),
        (lambda: ContinualConfig().replace(si_lambda=float("-inf")), r"method\.si_lambda=-inf: expected a finite number"),
    ],
)
def test_wrong_values_name_the_field(make, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError, match=message):
        make()
