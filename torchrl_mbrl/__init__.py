"""torchrl_mbrl: model-based RL (PETS, deep-ensemble world models, PILCO) as TorchRL citizens.

Public names are imported on first use (PEP 562), so importing one light submodule (e.g.
``torchrl_mbrl.models``) does not import torchrl; ``mbrl/CartPoleSwingUp-v0`` is registered
with gymnasium as soon as the package is imported.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import gymnasium as _gym

from torchrl_mbrl._common.lazy import lazy_exports
from torchrl_mbrl.envs.cartpole_swingup import ENV_ID as _SWINGUP_ID

if TYPE_CHECKING:
    from torchrl_mbrl.envs.tasks import Task, get_task, register_task
    from torchrl_mbrl.envs.wrappers import make_env

__version__ = "0.1.0"

if _SWINGUP_ID not in _gym.registry:
    _gym.register(
        id=_SWINGUP_ID,
        entry_point="torchrl_mbrl.envs.cartpole_swingup:CartPoleSwingUpEnv",
        max_episode_steps=40,
    )

_EXPORTS = {
    "Task": "torchrl_mbrl.envs.tasks",
    "get_task": "torchrl_mbrl.envs.tasks",
    "register_task": "torchrl_mbrl.envs.tasks",
    "make_env": "torchrl_mbrl.envs.wrappers",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

__all__ = ["Task", "__version__", "get_task", "make_env", "register_task"]
