"""A small procedural simulator that makes the embedded demo's data.

Users without GPUs or data sets run the whole study on simulated scenes A..E
(office, park, warehouse, street, home). The simulator writes real ROS 2
MCAP recordings (JPEG camera, odometry, JSON ground truth), so the demo
data goes through exactly the code real robot data goes through.

Modules, one job each:

* :mod:`sim.catalog`: object categories (colour, shape, size);
* :mod:`sim.themes`: the five scene themes and their robot platforms;
* :mod:`sim.world`: the world data structure and its queries;
* :mod:`sim.layout`: procedural floor plans, placement, relations;
* :mod:`sim.render`: the first-person camera (vectorised ray caster);
* :mod:`sim.groundtruth`: visible objects and relations per frame;
* :mod:`sim.planner`: collision-free paths for a disc robot;
* :mod:`sim.motion`: legs, stops, velocity profiles, odometry drift;
* :mod:`sim.recorder`: MCAP writing;
* :mod:`sim.config` / :mod:`sim.generate`: settings and the data set entry point.

Importing :mod:`sim` loads nothing heavy; the names below resolve lazily.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "SimConfig": "sim.config",
    "generate_dataset": "sim.generate",
    "build_world": "sim.layout",
    "World": "sim.world",
    "CameraSpec": "sim.render",
    "THEMES": "sim.themes",
    "CATEGORIES": "sim.catalog",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    return getattr(import_module(mod), name)
