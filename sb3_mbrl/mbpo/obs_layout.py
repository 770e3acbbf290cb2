"""How an observation space maps to the flat vectors MBPO's dynamics model works on (and back)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space

from torchrl_mbrl.envs.wrappers import GOAL_KEYS
from torchrl_mbrl.models.branches import Obs

__all__ = ["REFUSED", "ObsLayout", "is_vector"]

REFUSED = (
    "MBPO's dynamics model needs a flat numeric state: Box (non-image) and MultiBinary "
    "observations, or a Dict of them (its image/Discrete entries are then carried unchanged "
    "through model branches). Images (CnnPolicy) and Discrete/MultiDiscrete observations "
    "are not supported; use SB3's SAC for them"
)


def is_vector(space: spaces.Space) -> bool:
    """Whether MBPO's model can predict observations of ``space`` (Box non-image, MultiBinary)."""
    if isinstance(space, spaces.MultiBinary):
        return True
    return isinstance(space, spaces.Box) and not is_image_space(space, check_channels=False)


class ObsLayout:
    """How an observation space maps to the model's flat vectors (and back).

    ``vector_keys``: the Box (non-image) / MultiBinary entries, in a fixed order (goal envs:
    ``observation, achieved_goal, desired_goal`` first, then the dict's order); a flat vector
    of them is what termination functions and a registered Task see. ``state_keys``: those the
    dynamics model predicts (all vector keys but ``desired_goal``). ``carried_keys``: copied
    unchanged from a branch's start state (``desired_goal``, image and discrete entries).
    A non-dict space is one unnamed vector entry.

    :param space: The env's observation space (refused: images, Discrete/MultiDiscrete, nested)

    Examples:
        >>> box = spaces.Box(-1.0, 1.0, (2,))
        >>> layout = ObsLayout(spaces.Dict(
        ...     {"observation": box, "achieved_goal": box, "desired_goal": box}))
        >>> layout.state_keys, layout.carried_keys, layout.dim(layout.vector_keys)
        (['observation', 'achieved_goal'], ['desired_goal'], 6)
    """

    def __init__(self, space: spaces.Space) -> None:
        self.is_dict = isinstance(space, spaces.Dict)
        if not self.is_dict:
            if not is_vector(space):
                raise ValueError(f"{REFUSED}. Got observation space {space}.")
            self.shapes: dict[str | None, tuple[int, ...]] = {None: tuple(space.shape)}
            self.binary = {None: isinstance(space, spaces.MultiBinary)}
            self.vector_keys: list[Any] = [None]
            self.state_keys: list[Any] = [None]
            self.carried_keys: list[str] = []
            self.is_goal = False
            return
        entries = dict(space.spaces)
        for key, sub in entries.items():
            if isinstance(sub, (spaces.Dict, spaces.Tuple)):
                raise ValueError(f"{REFUSED}. Nested spaces are not supported (key {key!r}).")
        self.is_goal = all(k in entries and is_vector(entries[k]) for k in GOAL_KEYS)
        order = (
            [*GOAL_KEYS, *(k for k in entries if k not in GOAL_KEYS)]
            if self.is_goal
            else list(entries)
        )
        self.vector_keys = [k for k in order if is_vector(entries[k])]
        self.state_keys = [
            k for k in self.vector_keys if not (self.is_goal and k == "desired_goal")
        ]
        self.carried_keys = [k for k in order if k not in self.state_keys]
        if not self.state_keys:
            raise ValueError(f"{REFUSED}. The Dict {space} has no Box/MultiBinary entry to model.")
        self.shapes = {k: tuple(entries[k].shape) for k in self.vector_keys}
        self.binary = {k: isinstance(entries[k], spaces.MultiBinary) for k in self.vector_keys}

    @property
    def keys(self) -> list[str] | None:
        """The saved key order (``None`` for a non-dict space)."""
        return (
            [*self.vector_keys, *(k for k in self.carried_keys if k not in self.vector_keys)]
            if self.is_dict
            else None
        )

    def dim(self, keys: list[Any]) -> int:
        return int(sum(np.prod(self.shapes[k]) for k in keys))

    def _get(self, obs: Any, key: Any) -> Any:
        return obs if key is None else obs[key]

    def flat(self, obs: Any, keys: list[Any]) -> th.Tensor:
        """`[N, d]` float32 from observations `[N, *shape]` (a dict of them)."""
        parts = [th.as_tensor(self._get(obs, k)) for k in keys]
        n = parts[0].shape[0]
        sizes = [int(np.prod(self.shapes[k])) for k in keys]
        return th.cat([p.reshape(n, d).to(th.float32) for p, d in zip(parts, sizes)], dim=-1)

    def state(self, obs: Any) -> th.Tensor:
        return self.flat(obs, self.state_keys)

    def full(self, obs: Any) -> th.Tensor:
        return self.flat(obs, self.vector_keys)

    def round_binary(self, state: th.Tensor) -> th.Tensor:
        """MultiBinary entries of a predicted state thresholded to {0, 1}."""
        if not any(self.binary[k] for k in self.state_keys):
            return state
        out, start = state.clone(), 0
        for k in self.state_keys:
            size = int(np.prod(self.shapes[k]))
            if self.binary[k]:
                out[:, start : start + size] = (state[:, start : start + size] >= 0.5).to(
                    state.dtype
                )
            start += size
        return out

    def assemble(self, state: th.Tensor, template: Obs) -> Obs:
        """Observations from a flat predicted state `[N, d]`; carried keys from ``template``."""
        n = state.shape[0]
        if not self.is_dict:
            return state.reshape(n, *self.shapes[None])
        assert isinstance(template, dict)
        out, start = dict(template), 0
        for k in self.state_keys:
            size = int(np.prod(self.shapes[k]))
            out[k] = state[:, start : start + size].reshape(n, *self.shapes[k])
            start += size
        return out


    def next_obs(self, next_state: th.Tensor, obs: Obs) -> Obs:
        """Observations from a predicted state `[N, d]` (MultiBinary entries thresholded,
        carried keys from ``obs``): :class:`torchrl_mbrl.models.branches.BranchObservation`."""
        return self.assemble(self.round_binary(next_state), obs)
