"""A continual-learning method brought by one module (tests/test_extension_points.py registers it):
plain fine-tuning, like ``none``, declared under its own id."""

from __future__ import annotations

from continual.base import ContinualMethod, MethodSpec


class PlainFineTuning(ContinualMethod):
    spec = MethodSpec("ext-plain", "Plain fine-tuning (extension test)", "Plain FT", config_fields=("lwf_lambda",))
