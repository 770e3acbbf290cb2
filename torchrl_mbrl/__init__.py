"""torchrl_mbrl: model-based RL (PETS, deep-ensemble world models, PILCO) as TorchRL citizens."""

import gymnasium as _gym

from torchrl_mbrl.envs import Task, get_task, make_env, register_task

__version__ = "0.1.0"

if "mbrl/CartPoleSwingUp-v0" not in _gym.registry:
    _gym.register(
        id="mbrl/CartPoleSwingUp-v0",
        entry_point="torchrl_mbrl.envs.cartpole_swingup:CartPoleSwingUpEnv",
        max_episode_steps=40,
    )

__all__ = ["Task", "__version__", "get_task", "make_env", "register_task"]
