"""gecode_warp: GeCode morphology-control co-design on MuJoCo-Warp.

Thousands of different robots simulated at once from one padded superset model per task.
`gecode_warp.CoDesignEnv` (with `EnvActions`, `EnvObs`) is the vectorised env of `gecode_warp.env`; it is imported on
first use, so that the design and task modules load without mujoco_warp.
"""

from .design import DesignSpace, DesignState, LimbAttributes
from .tasks import TASK_NAMES, TaskSpec, get_task, paper_variant

_ENV_NAMES = ("CoDesignEnv", "EnvActions", "EnvObs")

__all__ = [
  "TASK_NAMES",
  "DesignSpace",
  "DesignState",
  "LimbAttributes",
  "TaskSpec",
  "get_task",
  "paper_variant",
  *_ENV_NAMES,
]


def __getattr__(name: str):
  if name in _ENV_NAMES:
    from . import env

    return getattr(env, name)
  raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
