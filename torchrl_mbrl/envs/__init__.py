"""Task layer: gymnasium wrappers, known reward/termination functions, model-based envs.

Names are imported on first use (PEP 562): the gymnasium side (``make_env``, ``get_task``)
does not import torchrl; ``ModelEnv`` and ``FlattenGoal`` do.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_mbrl._common.lazy import lazy_exports

if TYPE_CHECKING:
    from torchrl_mbrl.envs.cartpole_swingup import DEFAULT_ENV
    from torchrl_mbrl.envs.model_env import ModelEnv
    from torchrl_mbrl.envs.tasks import (
        Task,
        find_task,
        get_task,
        list_tasks,
        register_task,
        task_for_observation,
    )
    from torchrl_mbrl.envs.transforms import FlattenGoal
    from torchrl_mbrl.envs.wrappers import (
        GOAL_KEYS,
        FlattenGoalObservation,
        SeedOnFirstReset,
        make_env,
    )

_EXPORTS = {
    "DEFAULT_ENV": "torchrl_mbrl.envs.cartpole_swingup",
    "GOAL_KEYS": "torchrl_mbrl.envs.wrappers",
    "FlattenGoal": "torchrl_mbrl.envs.transforms",
    "FlattenGoalObservation": "torchrl_mbrl.envs.wrappers",
    "ModelEnv": "torchrl_mbrl.envs.model_env",
    "SeedOnFirstReset": "torchrl_mbrl.envs.wrappers",
    "Task": "torchrl_mbrl.envs.tasks",
    "find_task": "torchrl_mbrl.envs.tasks",
    "get_task": "torchrl_mbrl.envs.tasks",
    "list_tasks": "torchrl_mbrl.envs.tasks",
    "make_env": "torchrl_mbrl.envs.wrappers",
    "register_task": "torchrl_mbrl.envs.tasks",
    "task_for_observation": "torchrl_mbrl.envs.tasks",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

__all__ = [
    "DEFAULT_ENV",
    "GOAL_KEYS",
    "FlattenGoal",
    "FlattenGoalObservation",
    "ModelEnv",
    "SeedOnFirstReset",
    "Task",
    "find_task",
    "get_task",
    "list_tasks",
    "make_env",
    "register_task",
    "task_for_observation",
]
