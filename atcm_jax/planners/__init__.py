"""Planners: pure functions of what the robot observes (`base.Observation`), run by the
simulator `atcm_jax.sim`. ``"atcm"`` (the default) is the paper's system on its fused step
(`atcm_jax.step`); ``"atcm-sim"`` is the same system as a planner run by the simulator
(`atcm`: the same episodes, tested); ``"dwa"`` is ROS's dynamic window approach (`dwa`);
``"MODULE:ATTR"`` names a `base.Planner` of your own (docs/planners.md)."""
from __future__ import annotations

import importlib

from .base import Observation, Planner, PlannerMetrics

__all__ = ["Observation", "Planner", "PlannerMetrics", "get_planner", "BUILTIN"]

BUILTIN = ("atcm", "atcm-sim", "dwa")


def get_planner(name: str):
    """The `Planner` named `name`: ``"atcm-sim"``, ``"dwa"`` or ``"MODULE:ATTR"`` (an
    attribute that is a `Planner`). ``"atcm"`` returns None: ATCM runs on its fused step
    (`atcm_jax.step`). Raises ValueError for an unknown name or an attribute that is not a
    planner."""
    if name == "atcm":
        return None
    if name == "atcm-sim":
        from .atcm import PLANNER
        return PLANNER
    if name == "dwa":
        from .dwa import PLANNER
        return PLANNER
    if not isinstance(name, str) or ":" not in name:
        raise ValueError(f"planner: {name!r} is none of {', '.join(BUILTIN)} and not "
                         "MODULE:ATTR")
    mod, attr = name.split(":", 1)
    try:
        obj = getattr(importlib.import_module(mod), attr)
    except ImportError as e:
        raise ValueError(f"planner {name}: cannot import {mod} ({e})") from None
    except AttributeError:
        raise ValueError(f"planner {name}: {mod} has no attribute {attr!r}") from None
    if not isinstance(obj, Planner):
        raise ValueError(f"planner {name}: {attr} is not an atcm_jax.planners.Planner")
    return obj
