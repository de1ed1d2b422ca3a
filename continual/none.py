"""``none``: NoMaD-CL, plain sequential fine-tuning (no replay, no regulariser).

Every hook keeps the base class's no-op: the lower bound that shows how much
a scene overwrites the previous ones.
"""

from __future__ import annotations

from continual.base import ContinualMethod, MethodSpec


class NoReplay(ContinualMethod):
    spec = MethodSpec("none", "NoMaD-CL (No Replay)", "NoMaD-CL")
