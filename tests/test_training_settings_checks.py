"""Settings that would make a run silently something else are refused before anything is built."""

from __future__ import annotations

import pytest

from continual.base import ContinualConfig
from continual.registry import make_method
from pipeline.errors import ConfigError
from policies.nomad.config import preset
from training.launch import check_replay_share


@pytest.mark.parametrize("method", ["tiny-er", "visfeat", "euc", "hyp"])
def test_a_replay_share_that_rounds_to_no_sample_is_refused(method: str) -> None:
    cfg = ContinualConfig()  # replay_ratio 0.5: round(0.5 * 1) is 0, so a batch of 1 would replay nothing
    with pytest.raises(ConfigError, match=rf"rounds to 0 replayed samples per step, so {method} would train exactly as `none`"):
        check_replay_share(method, make_method(method, cfg, 0), cfg, preset("cpu", batch_size=1))
    check_replay_share(method, make_method(method, cfg, 0), cfg, preset("cpu", batch_size=3))  # round(1.5) = 2 samples


def test_no_replay_asked_for_or_none_possible_is_accepted() -> None:
    off = ContinualConfig().replace(replay_ratio=0.0)  # an ablation, on purpose
    check_replay_share("tiny-er", make_method("tiny-er", off, 0), off, preset("cpu", batch_size=1))
    cfg = ContinualConfig()
    check_replay_share("none", make_method("none", cfg, 0), cfg, preset("cpu", batch_size=1))  # no memory to replay from


def test_an_empty_scene_list_for_the_closed_loop_is_an_error_not_every_scene() -> None:
    from evaluation.comparison import comparison_scenes

    with pytest.raises(ConfigError, match="no scenes given"):
        comparison_scenes([], "")
    assert comparison_scenes([], None) == ["A", "B", "C", "D", "E"]  # left out: the simulator's scenes
