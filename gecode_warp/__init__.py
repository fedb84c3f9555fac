"""gecode_warp: GeCode morphology-control co-design on MuJoCo-Warp.

Thousands of different robots simulated at once from one padded superset model per task.
"""

from .design import DesignSpace, DesignState, LimbAttributes
from .tasks import TASK_NAMES, TaskSpec, get_task

__all__ = ["TASK_NAMES", "DesignSpace", "DesignState", "LimbAttributes", "TaskSpec", "get_task"]
