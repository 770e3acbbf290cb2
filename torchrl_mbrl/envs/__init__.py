"""Task layer: gymnasium wrappers, known reward/termination functions, model-based envs."""

from torchrl_mbrl.envs.model_env import ModelEnv
from torchrl_mbrl.envs.tasks import Task, get_task, list_tasks, register_task
from torchrl_mbrl.envs.transforms import FlattenGoal
from torchrl_mbrl.envs.wrappers import FlattenGoalObservation, SeedOnFirstReset, make_env

__all__ = [
    "FlattenGoal",
    "FlattenGoalObservation",
    "ModelEnv",
    "SeedOnFirstReset",
    "Task",
    "get_task",
    "list_tasks",
    "make_env",
    "register_task",
]
