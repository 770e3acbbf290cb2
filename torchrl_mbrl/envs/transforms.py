"""TorchRL transforms that give a plain ``GymEnv`` the observations the task layer expects."""

from __future__ import annotations

from typing import Any

from torchrl.envs.transforms import CatTensors

from torchrl_mbrl.envs.wrappers import GOAL_KEYS

__all__ = ["FlattenGoal"]


class FlattenGoal(CatTensors):
    """Concatenate a goal env's ``observation``, ``achieved_goal`` and ``desired_goal``.

    The TorchRL counterpart of :class:`~torchrl_mbrl.envs.FlattenGoalObservation` (what
    :func:`~torchrl_mbrl.envs.make_env` applies): the same order, so the result is what the
    goal envs' :class:`~torchrl_mbrl.envs.Task` (reward, termination) and a
    :class:`~torchrl_mbrl.envs.ModelEnv` built for them expect. It is ``CatTensors`` with
    the goal keys in that order (``CatTensors`` alone sorts its keys, which would put
    ``achieved_goal`` first).

    Keyword Args:
        out_key (NestedKey): where the flat `[*bs, o + 2 g]` observation goes (default
            ``"observation"``, replacing the env's own, so a planner's default keys work).
        del_keys (bool): drop the three parts (default ``True``).

    Examples:
        >>> import gymnasium_robotics  # registers the Fetch envs  # doctest: +SKIP
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("FetchReachDense-v4"), FlattenGoal())  # doctest: +SKIP
        >>> env.reset()["observation"].shape  # doctest: +SKIP
        torch.Size([16])
    """

    def __init__(self, *, out_key: Any = "observation", del_keys: bool = True) -> None:
        super().__init__(in_keys=list(GOAL_KEYS), out_key=out_key, del_keys=del_keys, sort=False)
