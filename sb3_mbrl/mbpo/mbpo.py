"""MBPO: Model-Based Policy Optimization as a drop-in stable-baselines3 ``SAC``."""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import logging
import math
import numbers
import os
import pathlib
import pickle
import random
import time
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.sac.policies import SACPolicy

from sb3_mbrl.buffers import MixedReplayBuffer, ModelPool, _obs_map, _take
from torchrl_mbrl._common.config import Config, option, spawn_seeds
from torchrl_mbrl._common.nonfinite import NonFiniteError, check_transition, is_finite
from torchrl_mbrl._common.serialization import (
    CheckpointError,
    atomic_write,
    check_writable,
    checkpoint_kind,
    load_checkpoint,
    save_checkpoint,
)
from torchrl_mbrl.diagnostics.lenses import (
    LENS_KEYS,
    OPEN_LOOP_HORIZONS,
    decision_metrics,
    model_lens_metrics,
    model_spread,
    off_support_fraction,
    open_loop_metrics,
)
from torchrl_mbrl.models.config import EnsembleConfig
from torchrl_mbrl.runs.run_dir import RunDirMixin, train_cli

__all__ = ["MBPO", "MBPOConfig", "SACOptions", "cli_main"]

_LOG = logging.getLogger(__name__)

SelfMBPO = TypeVar("SelfMBPO", bound="MBPO")

TerminationFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
Obs = th.Tensor | dict[str, th.Tensor]

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")

#: Small-data rules (see the class docstring): below these many real transitions per unit the
#: model fit and the rollout batch are scaled down; above them the configured values hold.
FIT_ROWS_PER_EPOCH = 10
ROLLOUTS_PER_REAL_ROW = 20
MIN_FIT_STEPS = 100
FULL_UPDATE_RATIO_ROWS = 5000

_REFUSED = (
    "MBPO's dynamics model needs a flat numeric state: Box (non-image) and MultiBinary "
    "observations, or a Dict of them (its image/Discrete entries are then carried unchanged "
    "through model branches). Images (CnnPolicy) and Discrete/MultiDiscrete observations "
    "are not supported; use SB3's SAC for them"
)


@dataclasses.dataclass
class SACOptions(Config):
    """SAC's constructor arguments that MBPO's config holds (and ``mbrl train mbpo`` exposes).

    One declaration each: the field is the default of :class:`MBPO`'s SAC parameter of the same
    name (``gradient_steps`` is MBPO's 20, not SB3's 1), the CLI flag, and the key in
    ``config.json``. A value given to the constructor (positionally or by name) overrides it.

    Examples:
        >>> opts = SACOptions().replace(net_arch=(64, 64), target_entropy=-0.05)
        >>> opts.sac_kwargs()["policy_kwargs"], opts.sac_kwargs()["target_entropy"]
        ({'net_arch': [64, 64]}, -0.05)
    """

    learning_rate: float = option(3e-4, help="SAC's learning rate (actor, critics, entropy)")
    buffer_size: int = option(1_000_000, help="real replay buffer size")
    learning_starts: int = option(
        100, help="random-action env steps before SAC's updates and the first model fit"
    )
    batch_size: int = option(256, help="SAC minibatch size")
    tau: float = option(0.005, help="Polyak coefficient of the target critics")
    gamma: float = option(0.99, help="discount factor")
    gradient_steps: int = option(
        20, help="SAC updates per env step (MBPO's update-to-data ratio; SB3's SAC default is 1)"
    )
    target_entropy: float | None = option(
        None, help="SAC's entropy target (None: SB3's 'auto', -dim(action))"
    )
    net_arch: tuple[int, ...] | None = option(
        None, help="actor and critic hidden widths (None: SB3's [256, 256])"
    )
    her: bool = option(
        False, help="HerReplayBuffer ('future' goals) for the real data (needs MultiInputPolicy)"
    )
    her_goals: int = option(4, help="HER: relabelled goals per real transition")

    def sac_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``SAC.__init__`` (``policy_kwargs`` only with ``net_arch``,
        ``replay_buffer_class`` only with ``her``)."""
        kwargs: dict[str, Any] = {
            name: getattr(self, name)
            for name in (
                "learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma",
                "gradient_steps",
            )
        }  # fmt: skip
        kwargs["target_entropy"] = "auto" if self.target_entropy is None else self.target_entropy
        if self.net_arch is not None:
            kwargs["policy_kwargs"] = {"net_arch": list(self.net_arch)}
        if self.her:
            from stable_baselines3 import HerReplayBuffer

            kwargs["replay_buffer_class"] = HerReplayBuffer
            kwargs["replay_buffer_kwargs"] = {
                "n_sampled_goal": self.her_goals,
                "goal_selection_strategy": "future",
            }
        return kwargs


#: SAC's parameters whose default lives in :class:`SACOptions` (``None`` in the signature).
_SAC_CONFIG_ARGS = (
    "learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma",
    "gradient_steps", "target_entropy",
)  # fmt: skip


@dataclasses.dataclass
class MBPOConfig(Config):
    """Every default of :class:`MBPO`: its own options, the ensemble's and SAC's.

    ``MBPO(policy, env)`` uses ``MBPOConfig.for_env(env_id)`` (the preset named by the env's id
    when there is one, else these defaults), as ``mbrl train mbpo --env ID`` does; constructor
    keywords override single fields by their flat names (``num_members=3``,
    ``rollout_batch_size=5000``, ``gradient_steps=10``). ``config.json`` of a run directory is
    :meth:`to_dict`, and :meth:`MBPO.load` rebuilds the agent's config from it.

    Presets (named by env id, each with the measurement behind it):

    - ``InvertedPendulum-v5``: the MBPO paper's InvertedPendulum configuration with [64, 64]
      SAC nets and a 3 x 200 ensemble capped at 50 epochs per fit;
    - ``Hopper-v5``: the MBPO authors' Hopper configuration (schedule ``(20, 150, 1, 15)``,
      5,000 exploration steps) with 20,000 branches per refit and a 50-epoch cap (CPU budget);
    - ``FetchReach-v4``: ``MultiInputPolicy`` + HER, 1-step branches.

    Examples:
        >>> cfg = MBPOConfig.for_env("InvertedPendulum-v5")
        >>> cfg.rollout_schedule, cfg.epoch_length, cfg.sac.gradient_steps
        ((1,), 250, 10)
        >>> MBPOConfig().replace(num_members=3).model.num_members
        3
        >>> MBPOConfig.from_dict(cfg.to_dict()) == cfg
        True
    """

    algo: ClassVar[str] = "mbpo"

    steps: int = option(100_000, help="env steps of a run (mbrl train; learn() without n)")
    policy: str = option(
        "MlpPolicy", help="SB3 policy ('MultiInputPolicy' for Dict/goal observations)"
    )
    rollout_schedule: tuple[int, ...] = option(
        (20, 150, 1, 15),
        help="branch length: one int, or min_epoch max_epoch min_length max_length (linear "
        "in between; the MBPO authors' Hopper schedule by default)",
    )
    epoch_length: int = option(1000, help="env steps per MBPO epoch (one history row each)")
    model_train_freq: int = option(
        250, help="refit the model and regenerate the branches every this many env steps"
    )
    rollout_batch_size: int = option(100_000, help="branches started per model rollout")
    real_ratio: float = option(0.05, help="fraction of every SAC minibatch from real data")
    model_retain_epochs: int = option(1, help="epochs of branches the model pool keeps")
    rollout_disagreement_threshold: float | None = option(
        None,
        help="EXTENSION, not original MBPO (None: off): also stop a branch where the "
        "ensemble's epistemic/aleatoric variance ratio exceeds this",
    )
    small_data_scaling: bool = option(
        True, help="scale the fit, rollout batch and updates down below 5,000 real transitions"
    )
    on_nonfinite: Literal["raise", "drop"] = option(
        "raise", help="a real transition with NaN/inf stops the run (raise) or is dropped (drop)"
    )
    eval_episodes: int = option(
        5,
        help="deterministic evaluation episodes per epoch row, on an env built from the env "
        "id (0, or an env given as an object: the row's return is the mean of the epoch's "
        "training episodes)",
    )
    progress: bool = option(True, help="progress bar (mbrl train; Python learn() keeps SB3's)")
    lenses: bool = option(
        True,
        help="log the three lenses (fidelity/*, uncertainty/*, decision/* keys) of the model "
        "at each refit, on the transitions collected since the last one",
    )
    lens_horizon: int = option(
        10,
        help="steps of the decision lens: the model's branch return from a real start state "
        "vs the real return of the next this many steps",
    )
    model_based: bool = option(
        True, cli=False,
        help="False: plain SAC on real data (the baseline, `mbrl train mbpo --algo sac`)",
    )
    model: EnsembleConfig = option(default_factory=EnsembleConfig, help="dynamics ensemble")
    dynamics_kwargs: dict[str, Any] = option(
        default_factory=dict, cli=False,
        help="other DynamicsModel keywords (e.g. ensemble_kwargs for the GaussianEnsemble)",
    )
    termination_kwargs: dict[str, Any] = option(
        default_factory=dict, cli=False, help="keywords of the learned TerminationModel"
    )
    model_fit_kwargs: dict[str, Any] = option(
        default_factory=dict, cli=False, help="keywords of DynamicsModel.fit at each refit"
    )
    sac: SACOptions = option(default_factory=SACOptions, help="SAC")

    presets: ClassVar[dict[str, dict[str, Any]]] = {
        # The MBPO paper's InvertedPendulum config (n_train_repeat 10, epoch 250, 100,000
        # one-step branches per 250 steps, target entropy -0.05, 500 random steps) with
        # [64, 64] SAC nets and a 3 x 200 ensemble, 50 epochs per fit: returns 1000 / 1000 /
        # 1000 at 3,000 env steps on seeds 0-2 (first reached at 2,500 / 3,000 / 2,000),
        # examples/benchmarks/results/mbpo_inverted_pendulum.md (2026-12-14, 2-core AMD EPYC).
        "InvertedPendulum-v5": {
            "steps": 3000, "rollout_schedule": (1,), "epoch_length": 250,
            "model_train_freq": 250, "rollout_batch_size": 100_000, "real_ratio": 0.05,
            "gradient_steps": 10, "learning_starts": 500, "small_data_scaling": False,
            "target_entropy": -0.05, "net_arch": (64, 64), "hidden_sizes": (200, 200, 200),
            "max_epochs": 50,
        },
        # The MBPO authors' Hopper config (rollout schedule [20, 150, 1, 15], 20 updates per
        # step, 5,000 random steps, 125 epochs of 1,000 steps) with 20,000 branches per refit
        # (paper 100,000) and a 50-epoch cap per fit to fit a CPU. Measured so far only with
        # the schedule (20, 100, 1, 15): evaluation return 558 at 9,000 env steps, PARTIAL
        # (stopped at 16,000), examples/benchmarks/results/mbpo_hopper.md (2026-12-14).
        "Hopper-v5": {
            "steps": 125_000, "learning_starts": 5000, "rollout_batch_size": 20_000,
            "max_epochs": 50, "small_data_scaling": False,
        },
        # MultiInputPolicy + HER (4 'future' goals), gamma 0.95, 500 random steps, 10 updates
        # per step, 1-step branches, 20,000 per 250 steps, 3 x 200 ensemble capped at 50
        # epochs: success rate >= 0.9 at 2,500 / 2,000 / 3,000 env steps on seeds 0 / 1 / 2,
        # SAC + HER <= 0.05 up to 3,000-5,000 (examples/benchmarks/results/
        # mbpo_fetch_reach.md, 2026-12-15, 2-core Xeon).
        "FetchReach-v4": {
            "steps": 5000, "policy": "MultiInputPolicy", "her": True, "gamma": 0.95,
            "learning_starts": 500, "gradient_steps": 10, "rollout_schedule": (1,),
            "rollout_batch_size": 20_000, "model_train_freq": 250, "epoch_length": 250,
            "hidden_sizes": (200, 200, 200), "max_epochs": 50, "small_data_scaling": False,
        },
    }  # fmt: skip

    def __post_init__(self) -> None:
        if isinstance(self.rollout_schedule, numbers.Integral):
            self.rollout_schedule = (int(self.rollout_schedule),)
        _check_schedule(self.rollout_schedule)
        for name in ("epoch_length", "model_train_freq", "rollout_batch_size",
                     "model_retain_epochs"):  # fmt: skip
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}.")
        if self.model.num_elites < 1 or self.model.num_members < 1:
            raise ValueError(
                f"need num_members >= 1 and num_elites >= 1 (capped at num_members), got "
                f"{self.model.num_members} and {self.model.num_elites}."
            )
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {self.real_ratio}.")
        if self.on_nonfinite not in ("raise", "drop"):
            raise ValueError(
                f"on_nonfinite must be 'raise' or 'drop', got {self.on_nonfinite!r}."
            )
        if self.eval_episodes < 0:
            raise ValueError(f"eval_episodes must be >= 0, got {self.eval_episodes}.")
        if self.lens_horizon < 1:
            raise ValueError(f"lens_horizon must be a positive integer, got {self.lens_horizon}.")

    @property
    def steps_below_one_epoch(self) -> bool:
        """Whether ``steps`` ends inside the first epoch (``0 < steps < epoch_length``): a run of
        that budget (``mbrl train``, a sweep trial) would log no evaluation row. ``learn(n)``
        itself takes any ``n``, as SB3's does."""
        return 0 < self.steps < self.epoch_length

    def dynamics_model_kwargs(self) -> dict[str, Any]:
        """Keywords of the :class:`~torchrl_mbrl.models.DynamicsModel` beyond its sizes:
        ``hidden_sizes``, ``trainer_kwargs`` and :attr:`dynamics_kwargs`."""
        kwargs = self.model.model_kwargs()
        kwargs.pop("num_members")
        kwargs.pop("num_elites")
        if not kwargs["trainer_kwargs"]:
            kwargs.pop("trainer_kwargs")
        return {**kwargs, **self.dynamics_kwargs}


def _from_ensemble_kwargs(ensemble_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Flat config overrides for the deprecated ``ensemble_kwargs=`` dict."""
    warnings.warn(
        "MBPO(ensemble_kwargs=...) is deprecated: pass hidden_sizes=, max_epochs=, "
        "trainer_kwargs= (MBPOConfig.model) and dynamics_kwargs= for other DynamicsModel "
        "keywords.",
        DeprecationWarning,
        stacklevel=3,
    )
    kwargs = dict(ensemble_kwargs)
    out: dict[str, Any] = {}
    if "hidden_sizes" in kwargs:
        out["hidden_sizes"] = tuple(kwargs.pop("hidden_sizes"))
    if "trainer_kwargs" in kwargs:
        out["trainer_kwargs"] = dict(kwargs.pop("trainer_kwargs"))
    if kwargs:
        out["dynamics_kwargs"] = kwargs
    return out


def _is_vector(space: spaces.Space) -> bool:
    if isinstance(space, spaces.MultiBinary):
        return True
    return isinstance(space, spaces.Box) and not is_image_space(space, check_channels=False)


class _NotAnMBPOFileError(ValueError, RuntimeError):
    # also a RuntimeError: SB3's load() re-raises those unchanged (its ValueError handler
    # would replace the message by a KeyError about DQN's optimizer)
    pass


class _ObsLayout:
    """How an observation space maps to the model's flat vectors (and back).

    ``vector_keys``: the Box (non-image) / MultiBinary entries, in a fixed order (goal envs:
    ``observation, achieved_goal, desired_goal`` first, then the dict's order); a flat vector
    of them is what termination functions and a registered Task see. ``state_keys``: those the
    dynamics model predicts (all vector keys but ``desired_goal``). ``carried_keys``: copied
    unchanged from a branch's start state (``desired_goal``, image and discrete entries).
    A non-dict space is one unnamed vector entry.
    """

    def __init__(self, space: spaces.Space) -> None:
        self.is_dict = isinstance(space, spaces.Dict)
        if not self.is_dict:
            if not _is_vector(space):
                raise ValueError(f"{_REFUSED}. Got observation space {space}.")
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
                raise ValueError(f"{_REFUSED}. Nested spaces are not supported (key {key!r}).")
        self.is_goal = all(k in entries and _is_vector(entries[k]) for k in GOAL_KEYS)
        order = (
            [*GOAL_KEYS, *(k for k in entries if k not in GOAL_KEYS)]
            if self.is_goal
            else list(entries)
        )
        self.vector_keys = [k for k in order if _is_vector(entries[k])]
        self.state_keys = [
            k for k in self.vector_keys if not (self.is_goal and k == "desired_goal")
        ]
        self.carried_keys = [k for k in order if k not in self.state_keys]
        if not self.state_keys:
            raise ValueError(f"{_REFUSED}. The Dict {space} has no Box/MultiBinary entry to model.")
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


class MBPO(RunDirMixin, SAC):
    """
    Model-Based Policy Optimization (MBPO) on top of SB3's Soft Actor-Critic.

    Paper: https://arxiv.org/abs/1906.08253 (Janner et al., 2019, "When to Trust Your Model").

    ``MBPO("MlpPolicy", env, ...)`` is used exactly like ``SAC("MlpPolicy", env, ...)``: SAC's
    parameters come first, positionally, in SAC's order; MBPO's own are keyword-only. On top
    of SAC, every ``model_train_freq`` env steps it

    1. fits a probabilistic dynamics-and-reward ensemble
       (:class:`torchrl_mbrl.models.DynamicsModel`, delta targets) on all real transitions,
       with a holdout split and early stopping; the fitted model is :attr:`dynamics_model`;
    2. starts branches from real states sampled from the replay buffer and rolls the current
       (stochastic) policy through the model for ``k`` steps, drawing an elite member per
       transition (TS1, as the paper's model sampling); a branch stops when the termination
       function says so. ``k`` follows a global schedule by epoch (``rollout_schedule``);
    3. stores the branch transitions in :attr:`model_pool`; SAC's minibatches take
       ``real_ratio`` of their rows from the real buffer and the rest from the pool
       (:class:`MixedReplayBuffer`).

    The real buffer is whatever SAC would build (``replay_buffer_class`` /
    ``replay_buffer_kwargs`` / ``n_steps`` / ``optimize_memory_usage`` behave as under SAC:
    ``ReplayBuffer``, ``DictReplayBuffer``, ``NStepReplayBuffer``, ``HerReplayBuffer``, ...),
    so n-step returns and HER relabelling apply to the real rows as under SAC. Model rows are
    one-step transitions.

    Observations: the model works on a flat vector of the Box (non-image) and MultiBinary
    parts of the observation (multi-dimensional ones flattened; MultiBinary predictions are
    thresholded to {0, 1}). For ``Dict`` observations the key order is fixed and saved
    (:attr:`obs_keys`); for goal envs (``observation``/``achieved_goal``/``desired_goal``)
    ``desired_goal`` is carried through a branch unchanged and model rewards come from the
    env's own vectorised ``compute_reward``. Image and Discrete entries of a Dict are carried
    unchanged through a branch (a warning says so). Refused at construction: image
    observations (``CnnPolicy``) and Discrete/MultiDiscrete observations.

    Termination of model transitions: ``termination_fn`` if given, else the registered
    :class:`torchrl_mbrl.envs.Task` of the env's id, else (EXTENSION, NOT ORIGINAL MBPO, whose
    code uses hand-written termination functions) a learned
    :class:`torchrl_mbrl.models.TerminationModel` trained at every model fit on the real
    terminations (time-limit truncations are not terminations), with one warning naming
    ``termination_fn=``. Its holdout accuracy/precision/recall are logged under ``model/``.
    Model rows are stored with the termination as ``done`` and no timeout, so branches cut by
    the rollout length still bootstrap. Model rows holding NaN/inf are never stored (counted
    in ``model/nonfinite_rows_cut``).

    Small-data rule (``small_data_scaling=True``, the default; keeps short runs such as SB3's
    own tests quick, and the configured values hold at scale): with ``n`` real transitions,

    - a refit runs at most ``max(n // 10, epochs of 100 optimiser steps)`` epochs (the
      trainer's ``max_epochs`` holds from ``10 * max_epochs`` transitions on, 3000 by default;
      an explicit ``model_fit_kwargs["max_epochs"]`` always wins);
    - a rollout starts ``min(rollout_batch_size, 20 * n)`` branches;
    - each update round runs ``max(1, round(gradient_steps * min(1, n / 5000)))`` SAC
      updates (a ``gradient_steps < 0`` setting is left alone).

    All three reach the configured values by 5000 real transitions, where the paper's runs
    start (its initial exploration); ``small_data_scaling=False`` uses them at every size.

    Actions: the replay buffer and the SAC networks work in the [-1, 1] scale; the dynamics
    model and the task work in the env's own units (flattened for multi-dimensional Boxes).

    Configuration: every default lives in :class:`MBPOConfig` (MBPO's options, the ensemble's
    :class:`~torchrl_mbrl.models.config.EnsembleConfig` and SAC's :class:`SACOptions`). A
    bare ``MBPO(policy, env)`` uses ``MBPOConfig.for_env(env_id)``: the env id's preset
    (``InvertedPendulum-v5``, ``Hopper-v5``, ``FetchReach-v4``) when there is one, else the
    defaults, as ``mbrl train mbpo --env ID`` does. SAC's parameters that the config holds
    default to ``None`` in the signature, meaning "the config's value"; any of them given here
    (positionally or by name) and any config field given by its flat name in
    ``**overrides`` override the config. :attr:`config` is the resolved config.

    Runs: :meth:`learn` logs one row per epoch to :attr:`history`; with ``out_dir`` the run
    directory holds ``config.json``, ``progress.csv``/``progress.json``,
    ``learning_curve.png``, ``summary.json`` and the checkpoint ``agent.zip`` (with the real
    replay buffer, the model pool and every generator's state), and
    ``MBPO.load(run_dir).learn(n)`` continues the run (see :meth:`learn`). Random streams:
    SB3 seeds its own (``set_random_seed``, as SAC); MBPO's branch sampling, dynamics model,
    termination model, evaluation episodes and episode resets each get a seed of
    ``spawn_seeds(seed, ...)``.

    :param policy: The policy model to use (``"MlpPolicy"``, ``"MultiInputPolicy"`` or a
        ``SACPolicy`` subclass)
    :param env: The environment to learn from (a gym env, a VecEnv, or an id; ids are built
        with :func:`torchrl_mbrl.envs.make_env`, which applies the task's make kwargs and
        flattens goal dicts unless the policy is ``"MultiInputPolicy"``)
    :param learning_rate: SAC learning rate (config: 3e-4)
    :param buffer_size: Real replay buffer size (config: 1_000_000)
    :param learning_starts: Random-action steps before SAC updates and the first model fit
        (config: 100)
    :param batch_size: SAC minibatch size (config: 256)
    :param tau: Polyak coefficient (config: 0.005)
    :param gamma: Discount factor (config: 0.99)
    :param train_freq: Update every ``train_freq`` env steps (default 1)
    :param gradient_steps: SAC updates per ``train_freq`` (config: 20, MBPO's update-to-data
        ratio; SB3's SAC default is 1)
    :param action_noise: Action noise for exploration (as SAC)
    :param replay_buffer_class: The real buffer's class (as SAC; default: chosen as SAC does,
        ``HerReplayBuffer`` with the config's ``her=True``)
    :param replay_buffer_kwargs: Keyword arguments for the real buffer (as SAC)
    :param optimize_memory_usage: As SAC (passed to the real buffer)
    :param n_steps: n-step returns for the real rows (as SAC)
    :param ent_coef: As SAC (default ``"auto"``)
    :param target_update_interval: As SAC (default 1)
    :param target_entropy: As SAC (config: ``None``, i.e. ``"auto"``)
    :param use_sde: As SAC (default False)
    :param sde_sample_freq: As SAC (default -1)
    :param use_sde_at_warmup: As SAC (default False)
    :param stats_window_size: As SAC (default 100)
    :param tensorboard_log: As SAC
    :param policy_kwargs: As SAC (its ``net_arch`` wins over the config's ``net_arch``)
    :param verbose: As SAC
    :param seed: As SAC; also the root of MBPO's own random streams
    :param device: As SAC; the dynamics model, the termination model and the pool live there
    :param config: The :class:`MBPOConfig` (default ``MBPOConfig.for_env(env_id)``)
    :param out_dir: Run directory to write (default: none)
    :param termination_fn: ``(obs, action, next_obs) -> bool [...]`` in env units, batched
        torch, on the flat vector of :attr:`obs_keys`' vector entries; or a ``Task``.
        Default: the registered task of the env's id, else a learned termination model
    :param dynamics_model_class: Class of the dynamics model (default
        :class:`torchrl_mbrl.models.DynamicsModel`; same constructor/``fit``/``sample`` contract)
    :param ensemble_kwargs: Deprecated: ``hidden_sizes``/``trainer_kwargs`` go to the config's
        ``model``, other keys to ``dynamics_kwargs``
    :param overrides: :class:`MBPOConfig` fields by their flat names, among them
        ``rollout_schedule`` (``(min_epoch, max_epoch, min_length, max_length)``: the branch
        length rises linearly from ``min_length`` at ``min_epoch`` to ``max_length`` at
        ``max_epoch``, with ``epoch = num_timesteps // epoch_length``; one int fixes it;
        default ``(20, 150, 1, 15)``, the MBPO authors' Hopper schedule), ``epoch_length``
        (1000), ``model_train_freq`` (250), ``rollout_batch_size`` (100_000; see the
        small-data rule), ``real_ratio`` (0.05), ``model_retain_epochs`` (1),
        ``num_members`` (7), ``num_elites`` (5), ``hidden_sizes``, ``max_epochs``,
        ``termination_kwargs`` (for the learned
        :class:`~torchrl_mbrl.models.TerminationModel`), ``model_fit_kwargs`` (for
        ``DynamicsModel.fit``), ``rollout_disagreement_threshold`` (EXTENSION, NOT ORIGINAL
        MBPO, default ``None``: off; when set, a branch also stops at a step whose ensemble
        disagreement, the mean over output dims of ``epistemic_var / aleatoric_var`` of the
        next-state prediction, exceeds it; the transition is not stored),
        ``on_nonfinite`` (what a real transition with a NaN/inf observation, next
        observation, reward or action does, checked before SB3 stores it: ``"raise"``
        (default) stops with a :class:`torchrl_mbrl._common.nonfinite.NonFiniteError` naming the
        env id,
        the env step and the field; ``"drop"`` drops it, counted under
        ``rollout/nonfinite_dropped``; with several envs the whole VecEnv step is dropped),
        ``small_data_scaling`` (the rule above; default True), ``eval_episodes`` (5),
        ``steps`` (100_000, ``learn()``'s default budget), ``model_based`` (False: the SAC
        baseline), ``lenses`` (True: log the three lenses at each refit, see
        :meth:`lens_metrics`), ``lens_horizon`` (10: steps of the decision lens' branches)

    Examples:
        >>> agent = MBPO("MlpPolicy", "Pendulum-v1", num_members=3, num_elites=2, seed=0)
        >>> agent.config.model.num_members, agent.gradient_steps, agent.rollout_schedule
        (3, 20, (20, 150, 1, 15))
        >>> agent.learn(300).history  # doctest: +SKIP
    """

    def __init__(
        self,
        policy: str | type[SACPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule | None = None,
        buffer_size: int | None = None,
        learning_starts: int | None = None,
        batch_size: int | None = None,
        tau: float | None = None,
        gamma: float | None = None,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int | None = None,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float | None = None,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        *,
        config: MBPOConfig | None = None,
        out_dir: str | os.PathLike[str] | None = None,
        termination_fn: TerminationFn | Any | None = None,
        dynamics_model_class: type | None = None,
        ensemble_kwargs: dict[str, Any] | None = None,
        **overrides: Any,
    ) -> None:
        made_env_id: str | None = None
        if isinstance(env, str):
            made_env_id, env = env, _make_env_for(env, policy)
        env_id = made_env_id or _gym_env_id(env)
        # -- the config: the env id's preset (or the defaults), then what the caller set
        sac_args = {
            "learning_rate": learning_rate, "buffer_size": buffer_size,
            "learning_starts": learning_starts, "batch_size": batch_size, "tau": tau,
            "gamma": gamma, "gradient_steps": gradient_steps, "target_entropy": target_entropy,
        }  # fmt: skip
        direct: dict[str, Any] = {}  # SAC arguments that are no config values (schedules)
        if callable(learning_rate):
            direct["learning_rate"] = sac_args.pop("learning_rate")
        if target_entropy == "auto":
            sac_args["target_entropy"] = None
            overrides.setdefault("target_entropy", None)
        overrides = {**{k: v for k, v in sac_args.items() if v is not None}, **overrides}
        if ensemble_kwargs is not None:
            overrides = {**_from_ensemble_kwargs(ensemble_kwargs), **overrides}
        if isinstance(overrides.get("rollout_schedule"), numbers.Integral):
            overrides["rollout_schedule"] = (int(overrides["rollout_schedule"]),)
        if isinstance(policy, str):
            overrides.setdefault("policy", policy)
        cfg = (config if config is not None else MBPOConfig.for_env(env_id)).replace(**overrides)
        if cfg.sac.her and policy == "MlpPolicy":
            raise ValueError(
                "this config uses HerReplayBuffer (her=True, e.g. the FetchReach-v4 preset), "
                "which needs Dict observations: use MBPO('MultiInputPolicy', ...) or her=False."
            )
        self._config_dict = cfg.to_dict()
        sac_kwargs = {**cfg.sac.sac_kwargs(), **direct}
        if policy_kwargs is not None:
            sac_kwargs["policy_kwargs"] = {**sac_kwargs.get("policy_kwargs", {}), **policy_kwargs}
        if replay_buffer_class is not None:
            sac_kwargs["replay_buffer_class"] = replay_buffer_class
            sac_kwargs.pop("replay_buffer_kwargs", None)
        if replay_buffer_kwargs is not None:
            sac_kwargs["replay_buffer_kwargs"] = replay_buffer_kwargs

        self.rollout_schedule = _check_schedule(cfg.rollout_schedule)
        self.epoch_length = int(cfg.epoch_length)
        self.model_train_freq = int(cfg.model_train_freq)
        self.rollout_batch_size = int(cfg.rollout_batch_size)
        self.real_ratio = float(cfg.real_ratio)
        self.model_retain_epochs = int(cfg.model_retain_epochs)
        self.num_members = int(cfg.model.num_members)
        self.num_elites = min(int(cfg.model.num_elites), self.num_members)  # as EnsembleConfig
        self.ensemble_kwargs = cfg.dynamics_model_kwargs()  # the DynamicsModel's other keywords
        self.termination_fn = termination_fn
        self.termination_kwargs = dict(cfg.termination_kwargs)
        self.model_fit_kwargs = dict(cfg.model_fit_kwargs)
        self.rollout_disagreement_threshold = cfg.rollout_disagreement_threshold
        self.dynamics_model_class = dynamics_model_class
        self.on_nonfinite = cfg.on_nonfinite
        self.small_data_scaling = bool(cfg.small_data_scaling)
        self.model_based = bool(cfg.model_based)
        self.lenses = bool(cfg.lenses)
        self.lens_horizon = int(cfg.lens_horizon)
        self.nonfinite_dropped = 0  # real transitions dropped (on_nonfinite="drop")
        self.nonfinite_actions_replaced = 0
        self.obs_keys: list[str] | None = None
        self._goal_reward: bool | None = None
        self._env_id: str | None = env_id
        self._made_env_id = made_env_id  # evaluation envs and load(run_dir) rebuild from it
        self._last_model_train_step: int | None = None
        self._num_model_fits = 0
        # latest model/* values, kept after the logger dumps (copied into the history rows)
        self.model_stats: dict[str, float] = {}
        # the latest refit's lens keys (fidelity/*, uncertainty/*, decision/*), as logged
        self.lens_stats: dict[str, float] = {}
        # -- the epoch rows and the checkpoints (see learn)
        self._epochs_logged = 0  # epoch rows in history
        self._checkpoint_due: int | None = None  # epochs when a checkpoint fell due
        self._checkpoints = 0  # episode-boundary checkpoints so far (their reset seeds)
        self._epoch_returns: list[float] = []  # training episodes finished in this epoch
        self._time_spent = (0.0, 0.0)  # wall, CPU seconds of learn() before this session
        self._session_start: tuple[float, float] | None = None
        self._resumed = False  # loaded from a checkpoint: learn() continues its count
        self._fresh_episode = False  # the env was just reset by _restart_episode
        self._episode_ended = False  # the last env step ended an episode (n_envs == 1)
        self._stream_seeds = _stream_seeds(seed)

        if replay_buffer_class is MixedReplayBuffer:
            warnings.warn(
                "replay_buffer_class=MixedReplayBuffer is deprecated: MBPO now composes the model "
                "pool with the real buffer SAC would build; leave replay_buffer_class unset.",
                DeprecationWarning,
                stacklevel=2,
            )
            sac_kwargs.pop("replay_buffer_class")
            rb_kwargs = dict(sac_kwargs.pop("replay_buffer_kwargs", None) or {})
            rb_kwargs.pop("model_buffer_size", None)
            self.real_ratio = float(rb_kwargs.pop("real_ratio", self.real_ratio))
            if rb_kwargs:
                sac_kwargs["replay_buffer_kwargs"] = rb_kwargs
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            train_freq=train_freq,
            action_noise=action_noise,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
            **sac_kwargs,
        )
        # SAC has checked the action space (AssertionError, as SAC); now the observation space.
        if getattr(self, "observation_space", None) is not None:
            self._layout = _ObsLayout(self.observation_space)
        if self.env is not None and self._env_id is None:
            self._env_id = _env_id(self.env)
        name = "MBPO" if self.model_based else "SAC (MBPO's baseline)"
        self._open_run_dir(out_dir, self._config_dict, title=f"{name} {env_id} seed {seed}")
        if _init_setup_model:
            self._setup_model()

    # --- setup -----------------------------------------------------------------------------
    def _setup_model(self) -> None:
        layout = _ObsLayout(self.observation_space)
        if self.obs_keys is not None and layout.keys != self.obs_keys:
            raise ValueError(
                f"the saved model's Dict key order is {self.obs_keys}, this env gives "
                f"{layout.keys}: use an env with the observation space it was trained on."
            )
        self._layout = layout
        self.obs_keys = layout.keys
        super()._setup_model()
        self.obs_dim = layout.dim(layout.state_keys)
        self.action_dim = int(np.prod(self.action_space.shape))
        kw: dict[str, Any] = {"dtype": th.float32, "device": self.device}
        self._action_low = th.as_tensor(self.action_space.low, **kw).reshape(-1)
        self._action_high = th.as_tensor(self.action_space.high, **kw).reshape(-1)
        carried = [k for k in layout.carried_keys if k != "desired_goal"]
        if carried:
            _LOG.warning(
                "MBPO's model does not predict the Dict entries %s (images/discrete): they are "
                "held at their start-state values through each model branch.",
                carried,
            )
        if self._goal_reward is None:  # decided once, then saved (a loaded model has no env)
            self._goal_reward = bool(
                layout.is_goal and self.env is not None and _has_compute_reward(self.env)
            )
        self._task, self._termination, self.termination_model = self._resolve_termination()
        self.dynamics_model = self._make_dynamics_model()
        self._rollout_generator = th.Generator(device=self.device)
        self._rollout_generator.manual_seed(self._stream_seeds["rollout"])
        # the lenses draw only from their own stream: logging them leaves the run unchanged
        self._lens_generator = th.Generator(device=self.device)
        self._lens_generator.manual_seed(self._lens_seed())
        self.model_pool = ModelPool(self.observation_space, self.action_dim, 0, device=self.device)
        self.model_pool.resize(self._model_pool_capacity(self.rollout_length, self._num_real()))

    # --- the one API of PETS, PILCO and MBPO -----------------------------------------------
    algo_name: ClassVar[str] = "mbpo"
    checkpoint_name: ClassVar[str] = "agent.zip"
    budget_unit: ClassVar[str] = "steps"
    run_logger_attr: ClassVar[str] = "run_logger"  # SB3's algorithms own `logger`

    @property
    def config(self) -> MBPOConfig:
        """The resolved :class:`MBPOConfig` (``config.json`` of a run directory)."""
        return MBPOConfig.from_dict(self._config_dict)

    @property
    def env_id(self) -> str | None:
        """The env's id (``None`` when the env has no spec)."""
        return self._env_id

    @property
    def budget_done(self) -> int:
        """Env steps run so far (:attr:`num_timesteps`)."""
        return int(self.num_timesteps)

    def learn(  # type: ignore[override]
        self: SelfMBPO,
        total_timesteps: int | None = None,
        callback: Any = None,
        log_interval: int = 4,
        tb_log_name: str = "MBPO",
        reset_num_timesteps: bool | None = None,
        progress_bar: bool = False,
    ) -> SelfMBPO:
        """
        Train for ``total_timesteps`` env steps (see SB3's ``learn``); :return: ``self``

        One row per MBPO epoch (``epoch_length`` env steps) goes to :attr:`history` (and the
        run directory's files): ``epoch``, ``env_steps``, ``return`` (the mean of
        ``eval_episodes`` deterministic episodes on a separate env built from the env id; for
        an env given as an object, or ``eval_episodes=0``, the mean return of the training
        episodes that ended in the epoch), ``return_std``, ``success`` (only where the
        evaluation env reports ``info["is_success"]``, e.g. the Fetch tasks: the fraction of
        the evaluation episodes that end in success, 0..1, read at each episode's last step
        as SB3's ``EvalCallback`` does), ``train_return``, ``episodes``,
        ``wall_time_s``, ``cpu_time_s`` (this run's learn() time, resumes included) and the
        latest ``model/*`` statistics, and (``lenses=True``) the latest refit's lens keys
        (:data:`torchrl_mbrl.diagnostics.lenses.LENS_KEYS`: ``fidelity/*``, ``uncertainty/*``,
        ``decision/*``; also recorded to SB3's logger under the same names): the keys
        measured before the refit on the transitions collected since the previous one
        (:meth:`lens_metrics`) and the refit's ``fidelity/holdout_nll``/``holdout_mse``
        (the fit report's, over the model's whole target: next-state deltas and the
        reward, standardised; the ``fresh`` keys cover the next state only). The first
        refit has no previous model: its row has the holdout keys only. With ``out_dir``,
        the checkpoint ``agent.zip`` and
        ``summary.json`` are written at the first episode end after each epoch's end (where
        the env starts a fresh, seeded episode, so a run resumed from it is the same run),
        at the latest one epoch later, and when ``learn`` returns.

        :param total_timesteps: Env steps to run (default: what is left of ``config.steps``)
        :param callback: As SAC
        :param log_interval: As SAC
        :param tb_log_name: As SAC
        :param reset_num_timesteps: As SAC; default ``True``, except for an agent that
            continues a run (loaded from a checkpoint, or with history rows): ``False``
        :param progress_bar: SB3's progress bar (default off, as in SB3; ``mbrl train``
            shows it unless ``--no-progress``)
        """
        if total_timesteps is None:
            total_timesteps = max(0, self.config.steps - self.num_timesteps)
        if reset_num_timesteps is None:
            reset_num_timesteps = not (self.history or self._resumed)
        if reset_num_timesteps:
            self._epochs_logged, self._checkpoint_due, self._epoch_returns = 0, None, []
        self._session_start = (time.perf_counter(), time.process_time())
        try:
            super().learn(
                total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
            self._iteration_done()
        finally:
            self._time_spent = self._elapsed()
            self._session_start = None
        self.write_checkpoint()
        return self

    def collect_rollouts(self, *args: Any, **kwargs: Any) -> Any:
        """SB3's collection, after the epoch bookkeeping of the iteration that just ended."""
        self._iteration_done()
        self._fresh_episode = False
        return super().collect_rollouts(*args, **kwargs)

    def _iteration_done(self) -> None:
        # Called between SB3's iterations (collect + train). At an epoch's end: its row and a
        # checkpoint. A checkpoint is exact (a run resumed from it is the same run) where the
        # env starts a new episode: this run and the resumed one both start it by a reset
        # with the same seed. Mid-episode (or with n_envs > 1) the epoch's checkpoint is
        # followed by an exact one at the first episode end, unless the next epoch ends first.
        boundary = self.n_envs == 1 and self._episode_ended
        epochs = self.num_timesteps // self.epoch_length
        if epochs > self._epochs_logged:
            self._log_epochs(epochs)
            self._checkpoint_due = epochs
            if not boundary:
                self.write_checkpoint()
        if self._checkpoint_due is not None and boundary:
            self._restart_episode(self._checkpoints)
            self._checkpoints += 1
            self._checkpoint_due = None
            self.write_checkpoint()

    def _restart_episode(self, index: int) -> None:
        """Reset the env with the ``index``-th seed of the ``episode_resets`` stream."""
        assert self.env is not None
        seq = np.random.SeedSequence([self._stream_seeds["episode_resets"], int(index)])
        self.env.seed(int(seq.generate_state(1)[0]))
        self._last_obs = self.env.reset()  # type: ignore[assignment]
        self._last_episode_starts = np.ones((self.env.num_envs,), dtype=bool)
        if self._vec_normalize_env is not None:
            self._last_original_obs = self._vec_normalize_env.get_original_obs()
        self._fresh_episode, self._episode_ended = True, False

    def _elapsed(self) -> tuple[float, float]:
        wall, cpu = self._time_spent
        if self._session_start is not None:
            wall += time.perf_counter() - self._session_start[0]
            cpu += time.process_time() - self._session_start[1]
        return wall, cpu

    def _update_info_buffer(
        self, infos: list[dict[str, Any]], dones: np.ndarray | None = None
    ) -> None:
        super()._update_info_buffer(infos, dones)
        self._episode_ended = dones is not None and bool(np.asarray(dones).all())
        for i, info in enumerate(infos):
            episode = info.get("episode")
            if (dones is None or dones[i]) and isinstance(episode, dict) and "r" in episode:
                self._epoch_returns.append(float(episode["r"]))

    def _log_epochs(self, epochs: int) -> None:
        """One history row per epoch that ended (several only when ``n_envs`` > an epoch)."""
        if self.out_dir is not None:
            try:
                check_writable(self.out_dir)
            except OSError as err:
                raise OSError(
                    err.errno,
                    f"{err.strerror}, found at the end of epoch {epochs - 1} (env step "
                    f"{self.num_timesteps}); the run stops here",
                ) from err
        evaluation, successes = self._evaluate_episodes(epochs - 1)
        train = np.asarray(self._epoch_returns, dtype=float)
        self._epoch_returns = []
        ret = evaluation if evaluation is not None else (train if train.size else None)
        wall, cpu = self._elapsed()
        while self._epochs_logged < epochs:
            row: dict[str, Any] = {
                "epoch": self._epochs_logged,
                "env_steps": int(self.num_timesteps),
                "return": None if ret is None else float(ret.mean()),
                "return_std": None if ret is None else float(ret.std()),
                "success": None if successes is None else float(successes.mean()),
                "train_return": float(train.mean()) if train.size else None,
                "episodes": int(train.size),
                "wall_time_s": round(wall, 3),
                "cpu_time_s": round(cpu, 3),
            }
            row.update({f"model/{k}": v for k, v in self.model_stats.items()})
            row.update(self.lens_stats)
            if self.on_nonfinite == "drop":
                row["nonfinite_dropped"] = int(self.nonfinite_dropped)
            self._log_row(row)
            self._epochs_logged += 1

    def evaluate(self, index: int = 0) -> np.ndarray | None:
        """
        Returns of ``config.eval_episodes`` deterministic episodes on a separate env built
        from the env id (episode ``j`` of evaluation ``index`` reset with its own seed of the
        ``evaluation`` stream); ``None`` without an env id or with ``eval_episodes=0``.

        :param index: Which evaluation (the epoch), for its episode seeds
        :return: The returns ``[eval_episodes]``
        """
        return self._evaluate_episodes(index)[0]

    def _evaluate_episodes(self, index: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """:meth:`evaluate`'s returns ``[eval_episodes]`` and the episodes' successes
        ``[n]`` (0/1): the env's ``info["is_success"]`` at each episode's last step, as SB3's
        ``EvalCallback`` reads it (``n`` counts the episodes whose last step reports it;
        ``None`` where none does, or without an evaluation)."""
        episodes = self.config.eval_episodes
        if episodes == 0 or self._made_env_id is None:
            return None, None
        env = self.__dict__.get("_eval_env")
        if env is None:
            env = self._eval_env = _make_env_for(self._made_env_id, self.policy_class)
        seq = np.random.SeedSequence([self._stream_seeds["evaluation"], int(index)])
        returns, successes = [], []
        for seed in seq.generate_state(episodes):
            obs, _ = env.reset(seed=int(seed))
            total, done, info = 0.0, False, {}
            while not done:
                action, _ = self.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, info = env.step(action)
                total += float(reward)
                done = bool(terminated or truncated)
            returns.append(total)
            if info.get("is_success") is not None:
                successes.append(float(bool(info["is_success"])))
        return np.asarray(returns), (np.asarray(successes) if successes else None)

    @property
    def mixed_buffer(self) -> MixedReplayBuffer:
        """The real replay buffer and :attr:`model_pool` as one sampler (what SAC trains on)."""
        return MixedReplayBuffer(self.replay_buffer, self.model_pool, self.real_ratio, self.gamma)  # type: ignore[arg-type]

    def _resolve_termination(self) -> tuple[Any, TerminationFn, th.nn.Module | None]:
        fn = self.termination_fn
        full_dim = self._layout.dim(self._layout.vector_keys)
        task = None
        if self._env_id is not None:
            from torchrl_mbrl.envs.tasks import get_task

            try:
                task = get_task(self._env_id)
            except KeyError:
                task = None
        if task is not None and task.obs_dim != full_dim:
            if not self._layout.is_dict:
                raise ValueError(
                    f"the registered Task of {self._env_id} expects {task.obs_dim} observation "
                    f"dims, the env has {full_dim}. Build the env with "
                    f"torchrl_mbrl.envs.make_env({self._env_id!r}) (it applies the task's make "
                    "kwargs), or pass termination_fn=... for this observation."
                )
            task = None
        if fn is not None:
            if hasattr(fn, "termination") and hasattr(fn, "obs_dim"):  # a Task
                return fn, fn.termination, None
            if not callable(fn):
                raise TypeError(f"termination_fn must be callable or a Task, got {type(fn)}.")
            return task, fn, None
        if task is not None:
            return task, task.termination, None
        from torchrl_mbrl.models.termination import TerminationModel

        # logged, not warnings.warn: SB3's own tests assert that SAC's code paths stay silent
        _LOG.warning(
            "MBPO found no termination function for env id %r: it learns one from the real "
            "terminations (an extension, not original MBPO). Pass termination_fn=(obs, action, "
            "next_obs) -> bool tensor to use the exact one.",
            self._env_id,
        )
        kwargs = dict(self.termination_kwargs)
        kwargs.setdefault("seed", self._stream_seeds["termination"])
        model = TerminationModel(full_dim, device=self.device, **kwargs)
        return None, model, model

    def _make_dynamics_model(self) -> th.nn.Module:
        cls = self.dynamics_model_class
        if cls is None:
            from torchrl_mbrl.models.dynamics import DynamicsModel

            cls = DynamicsModel
        kwargs = dict(self.ensemble_kwargs)
        task = self._task
        if task is not None and (self._layout.is_dict or task.action_dim != self.action_dim):
            task = None  # the model's state is not the task's observation
        kwargs.setdefault("task", task)
        return cls(
            self.obs_dim,
            self.action_dim,
            num_members=self.num_members,
            num_elites=self.num_elites,
            learn_reward=not self._goal_reward,
            device=self.device,
            seed=self._stream_seeds["dynamics"],
            **kwargs,
        )

    # --- schedule --------------------------------------------------------------------------
    @property
    def epoch(self) -> int:
        """MBPO epoch of the current step: ``num_timesteps // epoch_length``."""
        return int(self.num_timesteps // self.epoch_length)

    @property
    def rollout_length(self) -> int:
        """Branch length at the current epoch (the global schedule)."""
        min_epoch, max_epoch, min_len, max_len = self.rollout_schedule
        if self.epoch <= min_epoch or max_epoch <= min_epoch:
            return int(min_len if self.epoch <= min_epoch else max_len)
        frac = min(1.0, (self.epoch - min_epoch) / (max_epoch - min_epoch))
        return int(min_len + frac * (max_len - min_len))

    def effective_rollout_batch_size(self, num_real: int) -> int:
        """Branches per rollout with ``num_real`` real transitions (the small-data rule)."""
        if not self.small_data_scaling:
            return self.rollout_batch_size
        return max(1, min(self.rollout_batch_size, ROLLOUTS_PER_REAL_ROW * int(num_real)))

    def effective_gradient_steps(self, gradient_steps: int, num_real: int) -> int:
        """SAC updates per round with ``num_real`` real transitions (the small-data rule)."""
        if not self.small_data_scaling or self.gradient_steps <= 0:  # -1: as many as steps
            return gradient_steps
        frac = min(1.0, int(num_real) / FULL_UPDATE_RATIO_ROWS)
        return max(1, round(gradient_steps * frac))

    def effective_fit_epochs(self, num_real: int) -> int | None:
        """Epoch cap of a refit on ``num_real`` transitions (``None``: the trainer's own)."""
        if not self.small_data_scaling or "max_epochs" in self.model_fit_kwargs:
            return None
        trainer = getattr(self.dynamics_model, "trainer", None)
        cap = getattr(trainer, "max_epochs", None)
        if cap is None:
            return None
        num_train = max(1, int(num_real * (1.0 - getattr(trainer, "holdout_ratio", 0.2))))
        steps_per_epoch = math.ceil(num_train / max(1, getattr(trainer, "batch_size", 256)))
        floor = math.ceil(MIN_FIT_STEPS / steps_per_epoch)
        return int(min(cap, max(floor, int(num_real) // FIT_ROWS_PER_EPOCH)))

    def _model_pool_capacity(self, length: int, num_real: int) -> int:
        rollouts_per_epoch = max(1, self.epoch_length // self.model_train_freq)
        batch = self.effective_rollout_batch_size(num_real)
        return self.model_retain_epochs * rollouts_per_epoch * batch * length

    # --- real data -------------------------------------------------------------------------
    def _num_real(self) -> int:
        rb = self.replay_buffer
        return 0 if rb is None else int(rb.size() * rb.n_envs)

    def _real_indices(self, steps: int | None = None) -> np.ndarray:
        rb = self.replay_buffer
        assert rb is not None
        size = rb.size()
        if steps is None:
            idx = np.arange(size)
        else:
            steps = min(int(steps), size)
            idx = np.arange(rb.pos - steps, rb.pos) % rb.buffer_size
        if rb.optimize_memory_usage and rb.full:
            idx = idx[idx != rb.pos]  # its observation was overwritten by the newest next_obs
        return idx

    def real_transitions(
        self, steps: int | None = None
    ) -> tuple[Any, np.ndarray, Any, np.ndarray, np.ndarray]:
        """
        The stored real transitions, flattened over envs.

        :param steps: Only the newest this many env steps (default: all)
        :return: ``(obs, action, next_obs, reward [N], terminated [N])``: observations
            ``[N, *obs_shape]`` (a dict of them for Dict spaces), actions ``[N, a]`` in the
            [-1, 1] scale, ``terminated = dones * (1 - timeouts)`` (truncations are not
            terminations)
        """
        rb = self.replay_buffer
        assert rb is not None
        idx = self._real_indices(steps)
        n = len(idx) * rb.n_envs

        def rows(arr: np.ndarray) -> np.ndarray:
            return arr[idx].reshape(n, *arr.shape[2:])

        obs = _obs_map(rows, rb.observations)
        if rb.optimize_memory_usage:
            nxt = rb.observations[(idx + 1) % rb.buffer_size].reshape(n, *rb.observations.shape[2:])
        else:
            nxt = _obs_map(rows, rb.next_observations)
        act = rows(rb.actions).reshape(n, -1)
        rew = rows(rb.rewards).reshape(-1)
        timeouts = rows(rb.timeouts) if getattr(rb, "handle_timeout_termination", False) else 0.0
        done = (rows(rb.dones) * (1 - timeouts)).reshape(-1)
        return obs, act, nxt, rew, done

    # --- training --------------------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Refit the model and refresh the model pool when due, then run SAC's updates on
        mixed minibatches (:attr:`mixed_buffer`)."""
        if not self.model_based:  # the SAC baseline
            super().train(gradient_steps, batch_size)
            return
        last = self._last_model_train_step
        due = last is None or self.num_timesteps - last >= self.model_train_freq
        # the model needs a few rows to split off a holdout (learning_starts=0 reaches here
        # after one step); until then SAC trains on real data only
        if due and self._num_real() >= 10:
            start = time.perf_counter()
            self.train_dynamics_model()
            fitted = time.perf_counter()
            self.generate_branches()
            self._record("fit_time_s", fitted - start)
            self._record("rollout_time_s", time.perf_counter() - fitted)
            self._last_model_train_step = self.num_timesteps
        real, mixed = self.replay_buffer, self.mixed_buffer
        gradient_steps = self.effective_gradient_steps(gradient_steps, self._num_real())
        # SAC's update samples `self.replay_buffer`: hand it the mixed view for this call only
        self.replay_buffer = mixed  # type: ignore[assignment]
        try:
            super().train(gradient_steps, batch_size)
        finally:
            self.replay_buffer = real

    def _unscale_action(self, scaled: th.Tensor) -> th.Tensor:
        return self._action_low + 0.5 * (scaled + 1.0) * (self._action_high - self._action_low)

    def _to_torch(self, obs: Any) -> Any:
        return _obs_map(lambda a: th.as_tensor(a, device=self.device), obs)

    def train_dynamics_model(self) -> Any:
        """
        Fit :attr:`dynamics_model` (and the learned termination model, if any) on every real
        transition in the replay buffer.

        :return: The model's fit report (also logged under ``model/``)
        """
        to = dict(device=self.device, dtype=th.float32)
        lens: dict[str, float] = {}
        if self._num_model_fits > 0 and self._last_model_train_step is not None:
            fresh_steps = self.num_timesteps - self._last_model_train_step
            self._log_fresh_calibration(fresh_steps)
            if self.lenses:
                lens_start = time.perf_counter()
                lens = self.lens_metrics(fresh_steps)
                self._record("lens_time_s", time.perf_counter() - lens_start)
        obs, act, nxt, rew, done = self.real_transitions()
        if act.shape[0] < 2:
            raise ValueError("MBPO needs at least 2 real transitions before fitting the model.")
        layout = self._layout
        fit_kwargs = dict(self.model_fit_kwargs)
        epochs = self.effective_fit_epochs(act.shape[0])
        if epochs is not None:
            fit_kwargs["max_epochs"] = epochs
        report = self.dynamics_model.fit(
            layout.state(obs).to(**to),
            self._unscale_action(th.as_tensor(act, **to)),
            layout.state(nxt).to(**to),
            None if self._goal_reward else th.as_tensor(rew, **to),
            **fit_kwargs,
        )
        self._num_model_fits += 1
        self._log_fit_report(report)
        if self.lenses:
            for key in ("holdout_nll", "holdout_mse"):
                value = getattr(report, key, None)
                if isinstance(value, numbers.Real):
                    lens[f"fidelity/{key}"] = float(value)
            self._record_lenses(lens)
        if self.termination_model is not None:
            term = self.termination_model.fit(layout.full(nxt).to(**to), th.as_tensor(done, **to))
            self._record("termination_terminal_rows", term.num_terminal)
            for key in ("accuracy", "precision", "recall"):
                value = getattr(term, f"holdout_{key}")
                if math.isfinite(value):
                    self._record(f"termination_holdout_{key}", value)
        return report

    def _record(self, key: str, value: float) -> None:
        self.logger.record(f"model/{key}", value)
        self.model_stats[key] = float(value)

    @th.no_grad()
    def _log_fresh_calibration(self, env_steps: int) -> None:
        # The transitions collected since the last fit are out-of-sample for the current model:
        # score its one-step predictions on them before refitting (coverage of the central 68%
        # and 95% Gaussian intervals of the total variance; ideal 0.683 and 0.954).
        steps = env_steps // max(self.n_envs, 1)
        if steps < 1:
            return
        to = dict(device=self.device, dtype=th.float32)
        obs, act, nxt, rew, _ = self.real_transitions(steps)
        obs_t, nxt_t = self._layout.state(obs).to(**to), self._layout.state(nxt).to(**to)
        pred = self.dynamics_model.predict(obs_t, self._unscale_action(th.as_tensor(act, **to)))
        err = nxt_t - pred.next_obs_mean
        z = err.abs() / pred.total_var.clamp_min(1e-12).sqrt()
        self._record("fresh_obs_mse", float(err.pow(2).mean()))
        self._record("fresh_coverage_68", float((z <= 1.0).float().mean()))
        self._record("fresh_coverage_95", float((z <= 1.96).float().mean()))
        if getattr(pred, "reward_mean", None) is not None:
            reward_mse = float((th.as_tensor(rew, **to) - pred.reward_mean).pow(2).mean())
            self._record("fresh_reward_mse", reward_mse)

    def _record_lenses(self, lens: Mapping[str, float]) -> None:
        # in LENS_KEYS' order; the row gets exactly this refit's keys (none left from before)
        self.lens_stats = {k: float(lens[k]) for k in LENS_KEYS if k in lens}
        for key, value in self.lens_stats.items():
            self.logger.record(key, value)

    def _lens_seed(self) -> int:
        seeds = self._stream_seeds
        if "lenses" in seeds:
            return int(seeds["lenses"])
        # an agent saved before the stream existed: derive it from one of its own streams
        return int(np.random.SeedSequence([int(seeds["rollout"]), 17]).generate_state(1)[0])

    def _fresh_segments(
        self, steps: int
    ) -> tuple[tuple[Any, np.ndarray, Any, np.ndarray, np.ndarray], list[tuple[np.ndarray, bool]]]:
        """The newest ``steps`` env steps and their contiguous pieces of real trajectory.

        :return: ``(transitions, segments)``: ``transitions`` as :meth:`real_transitions`
            gives them (rows ``t * n_envs + e``, oldest first), and per env the row indices of
            each piece that runs without a break, with whether it ends in a termination. A
            piece ends at an episode end (termination or truncation) and wherever a row's
            ``next_obs`` is not the next row's ``obs`` (a reset without a done: a resumed run,
            a dropped non-finite transition)
        """
        rb = self.replay_buffer
        assert rb is not None
        transitions = self.real_transitions(steps)
        obs, _, nxt, _, terminated = transitions
        n_envs = rb.n_envs
        num_t = len(self._real_indices(steps))
        ends = rb.dones[self._real_indices(steps)].reshape(num_t, n_envs) > 0.5
        full_obs = self._layout.full(obs).reshape(num_t, n_envs, -1)
        full_nxt = self._layout.full(nxt).reshape(num_t, n_envs, -1)
        breaks = ends.copy()
        breaks[:-1] |= (full_nxt[:-1] != full_obs[1:]).any(-1).numpy()
        breaks[-1] = True
        segments = []
        for e in range(n_envs):
            start = 0
            for t in np.flatnonzero(breaks[:, e]):
                rows = np.arange(start, t + 1) * n_envs + e
                segments.append((rows, bool(terminated[rows[-1]] > 0.5)))
                start = t + 1
        return transitions, segments

    @th.no_grad()
    def lens_metrics(
        self, env_steps: int, *, max_starts: int = 64, num_particles: int = 8
    ) -> dict[str, float]:
        """
        The three lenses of the current :attr:`dynamics_model` on the newest ``env_steps``
        real env steps (:mod:`torchrl_mbrl.diagnostics.lenses`' keys; ``learn`` calls it before
        each refit
        with the steps since the last fit, which the model has not seen).

        - ``fidelity/fresh_*``, ``uncertainty/*``: one-step predictions of those transitions
          (:func:`~torchrl_mbrl.diagnostics.lenses.model_lens_metrics`, standardised target units);
        - ``fidelity/open_loop_rmse_h{h}``: the model rolled open-loop under the executed
          actions along the executed trajectory (env units), from start states of every
          contiguous piece of it (episode ends break it; per env), the pieces' RMSEs pooled
          per horizon weighted by their windows;
        - ``decision/*``: from up to ``max_starts`` real start states ``s_t`` of those steps
          (evenly spaced among the eligible ones), ``num_particles`` model branches of
          ``lens_horizon`` steps each under the current stochastic policy (TS1 and the
          termination function, as the training branches) give the predicted return, the
          undiscounted reward sum until the branch terminates or ends, averaged over
          particles and starts; the realised return is the reward sum of the same
          ``lens_horizon`` real steps ``t .. t + h - 1`` that the policy took from ``s_t``
          (fewer where the real episode terminated first; a start whose real continuation is
          cut by a truncation or the data's end is not eligible). ``exploitation_gap`` is
          predicted minus realised (positive: the model promised the policy more than the
          env gave). ``off_support_fraction``: the share of the branches' model queries
          ``(state, action)`` whose epistemic spread exceeds the 95th percentile of the
          spread at the model's training rows (the real rows before these steps, up to 4096
          evenly spaced).

        The draws (policy actions, members, noise) come from MBPO's own ``lenses`` stream;
        the run's generators are left as they were.

        :param env_steps: How many of the newest env steps (over all envs) to score
        :param max_starts: Start states of the decision lens
        :param num_particles: Model branches per start state
        :return: The lens keys measured (empty without data)
        """
        steps = int(env_steps) // max(self.n_envs, 1)
        if steps < 1 or self.replay_buffer is None or self._num_real() < 1:
            return {}
        model, layout, gen = self.dynamics_model, self._layout, self._lens_generator
        if not all(hasattr(model, a) for a in ("predict", "target_std", "input_mean")):
            # a custom dynamics_model_class with only the fit/sample contract
            _LOG.warning("MBPO lenses: %s has no predict/target_std: no lens keys logged.",
                         type(model).__name__)
            return {}
        to = dict(device=self.device, dtype=th.float32)
        (obs, act, nxt, rew, _), segments = self._fresh_segments(steps)
        state, next_state = layout.state(obs).to(**to), layout.state(nxt).to(**to)
        action = self._unscale_action(th.as_tensor(act, **to))
        out = dict(model_lens_metrics(model, state, action, next_state))

        # fidelity: open-loop along each contiguous piece, pooled per horizon
        sq_sum: dict[str, float] = {}
        windows: dict[str, int] = {}
        for rows, _ in segments:
            seg_obs = th.cat([state[rows], next_state[rows[-1:]]])
            try:
                piece = open_loop_metrics(model, seg_obs, action[rows], generator=gen)
            except NonFiniteError:
                continue  # a model that diverges here has no finite open-loop error to pool
            if not piece:
                continue
            h_max = max(int(k.rsplit("_h", 1)[1]) for k in piece)
            count = min(32, len(rows) - h_max + 1)  # open_loop_metrics' windows (max_starts)
            for key, value in piece.items():
                sq_sum[key] = sq_sum.get(key, 0.0) + count * value**2
                windows[key] = windows.get(key, 0) + count
        for h in OPEN_LOOP_HORIZONS:
            key = f"fidelity/open_loop_rmse_h{h}"
            if windows.get(key):
                out[key] = math.sqrt(sq_sum[key] / windows[key])

        # decision: model branches vs the real continuation from the same start states
        horizon = self.lens_horizon
        starts, realised = [], []
        for rows, terminated in segments:
            for i in range(len(rows)):
                if i + horizon <= len(rows) or terminated:
                    starts.append(rows[i])
                    realised.append(float(rew[rows[i : i + horizon]].sum()))
        if not starts:
            return out
        pick = np.unique(np.linspace(0, len(starts) - 1, min(max_starts, len(starts))).round())
        pick = pick.astype(int)
        start_rows = np.asarray(starts)[pick]
        realised_return = float(np.mean(np.asarray(realised)[pick]))
        branch = self._to_torch(_take(obs, np.repeat(start_rows, num_particles)))
        num = len(start_rows) * num_particles
        ret = th.zeros(num, device=self.device)
        alive = th.ones(num, dtype=th.bool, device=self.device)
        queries: list[tuple[th.Tensor, th.Tensor]] = []
        devices = [self.device] if self.device.type == "cuda" else []
        self.policy.set_training_mode(False)
        with th.random.fork_rng(devices=devices):  # the policy's draws, from the lens stream
            policy_seed = int(th.randint(2**62, (1,), generator=gen, device=gen.device))
            th.default_generator.manual_seed(policy_seed)
            if devices:
                index = th.cuda.current_device() if self.device.index is None else self.device.index
                th.cuda.default_generators[index].manual_seed(policy_seed)
            for _ in range(horizon):
                if not bool(alive.any()):
                    break
                _, b_action, b_state, branch, reward, done, finite = self._branch_step(branch, gen)
                alive &= finite
                queries.append((b_state[alive], b_action[alive]))
                ret += th.where(alive, reward, th.zeros_like(reward))
                alive &= ~done
        predicted_return = float(ret.reshape(len(start_rows), num_particles).mean())
        off_support = None
        reference = self._lens_reference_rows(steps)
        if reference is not None and queries:
            try:
                query_spread = model_spread(
                    model, th.cat([q[0] for q in queries]), th.cat([q[1] for q in queries])
                )
                off_support = off_support_fraction(query_spread, model_spread(model, *reference))
            except NonFiniteError:
                off_support = None
        out.update(decision_metrics(predicted_return, realised_return, off_support=off_support))
        return out

    def _lens_reference_rows(
        self, fresh_steps: int, max_rows: int = 4096
    ) -> tuple[th.Tensor, th.Tensor] | None:
        """Up to ``max_rows`` evenly spaced real ``(state, action)`` rows (env units) other
        than the newest ``fresh_steps`` env steps: what the current model was fitted on."""
        rb = self.replay_buffer
        assert rb is not None
        idx = self._real_indices()
        keep = ~np.isin(idx, self._real_indices(fresh_steps))
        if not keep.any():
            return None
        obs, act, *_ = self.real_transitions()
        rows = np.flatnonzero(np.repeat(keep, rb.n_envs))
        rows = rows[np.unique(np.linspace(0, len(rows) - 1, min(max_rows, len(rows))).round())
                    .astype(int)]
        to = dict(device=self.device, dtype=th.float32)
        state = self._layout.state(_take(obs, rows)).to(**to)
        return state, self._unscale_action(th.as_tensor(act[rows], **to))

    def _log_fit_report(self, report: Any) -> None:
        self._record("fits", self._num_model_fits)
        if report is None:
            return
        fields = dataclasses.asdict(report) if dataclasses.is_dataclass(report) else {}
        extra = fields.pop("extra", None) or {}
        for key, value in {**fields, **dict(extra)}.items():
            if key == "elites" and value is not None:
                self.logger.record("model/elites", " ".join(str(int(e)) for e in value))
            elif isinstance(value, numbers.Real) and math.isfinite(float(value)):
                self._record(key, float(value))

    def _policy_obs(self, obs: Obs) -> Obs:
        # SAC learns on VecNormalize-normalised observations; the model pool keeps raw ones
        # (like SB3's buffers), so normalise here for the branch policy.
        env = self._vec_normalize_env
        if env is None or not isinstance(env, VecNormalize) or not env.norm_obs:
            return obs
        if isinstance(obs, dict):
            normed = env.normalize_obs({k: v.cpu().numpy() for k, v in obs.items()})
            return {k: th.as_tensor(v, device=self.device) for k, v in normed.items()}  # type: ignore[union-attr]
        mean = th.as_tensor(env.obs_rms.mean, dtype=obs.dtype, device=obs.device)
        var = th.as_tensor(env.obs_rms.var, dtype=obs.dtype, device=obs.device)
        return th.clamp((obs - mean) / th.sqrt(var + env.epsilon), -env.clip_obs, env.clip_obs)

    def _goal_rewards(self, next_obs: dict[str, th.Tensor]) -> th.Tensor:
        achieved = next_obs["achieved_goal"].cpu().numpy()
        desired = next_obs["desired_goal"].cpu().numpy()
        infos = [{} for _ in range(achieved.shape[0])]
        assert self.env is not None
        reward = self.env.env_method("compute_reward", achieved, desired, infos, indices=[0])[0]
        return th.as_tensor(np.asarray(reward, dtype=np.float32), device=self.device).reshape(-1)

    @th.no_grad()
    def generate_branches(self) -> dict[str, float]:
        """
        Roll the current policy through the model from real start states; fill the model pool.

        All branches advance together, one batched policy call and one batched model call per
        step, on torch tensors on ``device``. Terminated branches, and rows with a non-finite
        prediction, are dropped from the following steps; non-finite rows are never stored.

        :return: Rollout statistics (also logged under ``model/``)
        """
        layout, pool = self._layout, self.model_pool
        length = self.rollout_length
        n_real = self._num_real()
        pool.resize(self._model_pool_capacity(length, n_real))
        batch = self.effective_rollout_batch_size(n_real)
        gen = self._rollout_generator
        obs_all, *_ = self.real_transitions()
        num_start = len(next(iter(obs_all.values()))) if isinstance(obs_all, dict) else len(obs_all)
        start = th.randint(num_start, (batch,), generator=gen, device=self.device).cpu().numpy()
        obs = self._to_torch(_take(obs_all, start))

        self.policy.set_training_mode(False)
        num_rows, reward_sum, num_done, num_uncertain, num_cut = 0, 0.0, 0, 0, 0
        for _ in range(length):
            if int(layout.state(obs).shape[0]) == 0:
                break
            scaled, action, state, next_obs, reward, done, finite = self._branch_step(obs, gen)
            keep = finite.clone()
            num_cut += int((~finite).sum())
            if self.rollout_disagreement_threshold is not None:
                # Extension (not original MBPO): cut branches where the ensemble disagrees.
                certain = self._disagreement(state, action) <= self.rollout_disagreement_threshold
                num_uncertain += int((finite & ~certain).sum())
                keep &= certain
            if not bool(keep.all()):
                sel = keep.nonzero().reshape(-1)
                obs, next_obs = _take(obs, sel), _take(next_obs, sel)
                scaled, reward, done = scaled[sel], reward[sel], done[sel]
            num_cut += pool.add(obs, scaled, next_obs, reward, done)
            num_rows += int(scaled.shape[0])
            reward_sum += float(reward.sum())
            num_done += int(done.sum())
            alive = (~done).nonzero().reshape(-1)
            obs = _take(next_obs, alive)
        stats = {
            "rollout_length": float(length),
            "rollout_batch_size": float(batch),
            "branch_transitions": float(num_rows),
            "mean_branch_reward": reward_sum / max(num_rows, 1),
            "branch_termination_rate": num_done / max(num_rows, 1),
            "model_pool_size": float(pool.size()),
            "nonfinite_rows_cut": float(num_cut),
            "epoch": float(self.epoch),
        }
        if self.rollout_disagreement_threshold is not None:
            stats["disagreement_stops"] = float(num_uncertain)
        for key, value in stats.items():
            self._record(key, value)
        return stats

    def _branch_step(self, obs: Obs, gen: th.Generator) -> tuple[th.Tensor, ...]:
        """One model step of branches at ``obs`` (`[n, ...]`) under the stochastic policy.

        The policy samples from the global torch generator (as SB3's), the model (TS1: a fresh
        elite per row) from ``gen``. :return: ``(scaled_action [n, a], action [n, a] (env
        units), state [n, o], next_obs, reward [n], done [n] bool, finite [n] bool)``; rows
        with a non-finite prediction hold zeros where ``finite`` is False
        """
        layout = self._layout
        n = int(layout.state(obs).shape[0])
        scaled = self.actor(self._policy_obs(obs), deterministic=False).reshape(n, self.action_dim)
        action = self._unscale_action(scaled)
        state = layout.state(obs).to(self.device)
        next_state, reward, _ = self.dynamics_model.sample(
            state, action, propagation="ts1", generator=gen, allow_nonfinite=True
        )
        finite = th.isfinite(next_state).all(-1)
        next_state = layout.round_binary(th.nan_to_num(next_state))
        next_obs = layout.assemble(next_state, obs)
        if self._goal_reward:
            reward = self._goal_rewards(next_obs)  # type: ignore[arg-type]
        elif reward is None:
            raise ValueError("MBPO's dynamics model must learn the reward (learn_reward=True).")
        reward = reward.reshape(-1)
        finite &= th.isfinite(reward)
        done = self._termination(layout.full(obs), action, layout.full(next_obs))
        done = done.reshape(-1).to(th.bool)
        return scaled, action, state, next_obs, reward, done, finite

    def _disagreement(self, state: th.Tensor, action: th.Tensor) -> th.Tensor:
        pred = self.dynamics_model.predict(state, action)
        return (pred.epistemic_var / pred.aleatoric_var.clamp_min(1e-12)).mean(dim=-1)

    # --- real transitions: NaN stopped where it enters ---------------------------------------
    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """
        Check every real transition before SB3 stores it (see ``on_nonfinite``).

        Checked per env: ``obs`` (what the policy acted on), ``action`` (buffer scale),
        ``reward`` and ``next_obs`` (``infos[i]["terminal_observation"]`` at an episode end),
        all unnormalised, as stored. The step named in errors is :attr:`num_timesteps` after
        this step (for one env: the 1-based count of env steps).
        """
        vec_norm = self._vec_normalize_env
        if vec_norm is not None:
            obs, next_obs = self._last_original_obs, vec_norm.get_original_obs()
            reward_ = vec_norm.get_original_reward()
        else:
            obs, next_obs, reward_ = self._last_obs, new_obs, reward
        terminal: dict[int, Any] = {}
        for i, done in enumerate(dones):
            if done and infos[i].get("terminal_observation") is not None:
                term = infos[i]["terminal_observation"]
                terminal[i] = term if vec_norm is None else vec_norm.unnormalize_obs(term)
        # next_obs rows of ended episodes hold the reset obs: checked as `obs` next step
        live = (
            next_obs
            if not terminal
            else _take(next_obs, [i for i in range(len(dones)) if i not in terminal])
        )
        if (  # one vectorised check; the per-env loop below only runs to name the culprit
            is_finite(obs)
            and is_finite(buffer_action)
            and is_finite(reward_)
            and is_finite(live)
            and all(is_finite(t) for t in terminal.values())
        ):
            super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
            return
        name = self._env_id or "env"
        for i in range(len(dones)):
            fields: dict[str, Any] = {
                "obs": _take(obs, i),
                "action": buffer_action[i],
                "reward": reward_[i],
            }
            if i in terminal:
                fields["next_obs (infos['terminal_observation'])"] = terminal[i]
            else:
                fields["next_obs"] = _take(next_obs, i)
            if not check_transition(
                env_id=name if len(dones) == 1 else f"{name} (env {i} of {len(dones)})",
                step=self.num_timesteps,
                on_nonfinite=self.on_nonfinite,  # type: ignore[arg-type]
                **fields,
            ):
                break
        else:  # every row passes on its own (the batched check saw only reset observations)
            super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
            return
        # on_nonfinite="drop": store nothing from this VecEnv step, move on as SB3 would
        if self.nonfinite_dropped == 0:
            warnings.warn(
                f"{name}: dropped a non-finite real transition at env step {self.num_timesteps} "
                "(on_nonfinite='drop'); drops are counted under rollout/nonfinite_dropped.",
                stacklevel=2,
            )
        self.nonfinite_dropped += len(dones)
        self.logger.record("rollout/nonfinite_dropped", self.nonfinite_dropped)
        self._last_obs = new_obs  # type: ignore[assignment]
        if vec_norm is not None:
            self._last_original_obs = next_obs

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: Any = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """SB3's exploration action; under ``on_nonfinite="drop"`` a non-finite one is replaced."""
        action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)
        if self.on_nonfinite == "drop":
            # After a dropped non-finite observation the policy's action is NaN too; the env
            # gets a uniform random action instead (as before learning_starts), counted.
            bad = ~np.isfinite(buffer_action.reshape(n_envs, -1)).all(axis=1)
            if bool(bad.any()):
                random = np.stack([self.action_space.sample() for _ in range(int(bad.sum()))])
                action, buffer_action = action.copy(), buffer_action.copy()
                action[bad] = random
                buffer_action[bad] = self.policy.scale_action(random)
                self.nonfinite_actions_replaced += int(bad.sum())
                self.logger.record(
                    "rollout/nonfinite_actions_replaced", self.nonfinite_actions_replaced
                )
        return action, buffer_action

    def dump_logs(self) -> None:
        """Write SB3's rollout/time logs, plus the non-finite drop counts under ``drop``."""
        if self.on_nonfinite == "drop":
            self.logger.record("rollout/nonfinite_dropped", self.nonfinite_dropped)
            self.logger.record(
                "rollout/nonfinite_actions_replaced", self.nonfinite_actions_replaced
            )
        super().dump_logs()

    # --- the model pool on disk ------------------------------------------------------------
    def save_model_pool(self, path: str | os.PathLike[str]) -> None:
        """Write :attr:`model_pool` to ``path`` (tensors only, loads with ``weights_only``)."""
        self.model_pool.save(path)

    def load_model_pool(self, path: str | os.PathLike[str]) -> None:
        """Read a pool written by :meth:`save_model_pool`; never unpickles objects."""
        self.model_pool.load(path)

    @staticmethod
    def _pool_path(path: Any) -> pathlib.Path | None:
        if isinstance(path, (str, os.PathLike)):
            p = pathlib.Path(path)
            return p.with_name(p.name + ".model_pool.pt")
        return None

    def save_replay_buffer(self, path: Any) -> None:
        """
        Save the real replay buffer as SB3 does (a pickle, of the user's buffer class) and, for
        a file path, the model pool beside it as ``<path>.model_pool.pt`` (tensors only).
        """
        super().save_replay_buffer(path)
        pool_path = self._pool_path(path)
        if pool_path is not None:
            suffix = "" if str(path).endswith(".pkl") else ".pkl"
            self.save_model_pool(self._pool_path(str(path) + suffix) or pool_path)

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        """Load a replay buffer saved by :meth:`save_replay_buffer` (and its model pool, when
        ``<path>.model_pool.pt`` exists). The pickle part is trusted as SB3's is."""
        super().load_replay_buffer(path, truncate_last_traj)
        if isinstance(path, (str, os.PathLike)):
            suffix = "" if str(path).endswith(".pkl") else ".pkl"
            pool_path = self._pool_path(str(path) + suffix)
            if pool_path is not None and pool_path.is_file():
                self.load_model_pool(pool_path)

    # --- resume: what a run continued from a checkpoint needs to be the same run --------------
    def _save_checkpoint(self, path: pathlib.Path) -> pathlib.Path:
        if self._session_start is not None:  # the checkpoint holds the time spent so far
            self._time_spent = self._elapsed()
            self._session_start = (time.perf_counter(), time.process_time())
        self.save(path, resume_state=True)
        return path

    def _generators(self) -> dict[str, th.Generator]:
        """MBPO's torch generators by name (those the dynamics/termination models have)."""
        gens = {"rollout": self._rollout_generator, "lenses": self._lens_generator}
        for name, owner in (
            ("dynamics_sample", self.dynamics_model),
            ("dynamics_trainer", getattr(self.dynamics_model, "trainer", None)),
            ("termination", self.termination_model),
        ):
            gen = getattr(owner, "generator", None)
            if isinstance(gen, th.Generator):
                gens[name] = gen
        return gens

    def _write_resume_state(self, archive: zipfile.ZipFile) -> None:
        arrays: dict[str, np.ndarray] = {}
        np_state = np.random.get_state()  # noqa: NPY002 (SB3 samples its buffers with it)
        arrays["rng/numpy_global"] = np_state[1]  # type: ignore[index]
        arrays["rng/torch_global"] = th.get_rng_state().numpy()
        for name, gen in self._generators().items():
            arrays[f"rng/{name}"] = gen.get_state().numpy()
        buffer: dict[str, Any] = {}
        if self.replay_buffer is not None:
            buffer = _buffer_state(self.replay_buffer, arrays)
        state = {
            "format": 1,
            # the env has just started an episode from a seeded reset that load repeats
            "exact": bool(self._fresh_episode and self.n_envs == 1),
            "numpy_global": [np_state[0], *[_py(v) for v in np_state[2:]]],  # type: ignore[index]
            "python_random": _py(random.getstate()),
            "action_space": self.action_space.np_random.bit_generator.state,
            "replay_buffer": buffer,
        }
        archive.writestr(_RESUME_ENTRY, json.dumps(state))
        # object arrays (HER's infos: dicts) are pickled, as SB3 pickles its buffers; the
        # rest loads with allow_pickle=False
        objects = {k: arrays.pop(k) for k in list(arrays) if arrays[k].dtype == object}
        if objects:
            archive.writestr(_RESUME_OBJECTS_ENTRY, pickle.dumps(objects))
        npz = io.BytesIO()
        np.savez(npz, **arrays)
        archive.writestr(_RESUME_ARRAYS_ENTRY, npz.getvalue())
        pool = io.BytesIO()
        th.save(self.model_pool.ring_state(), pool)
        archive.writestr(_RESUME_POOL_ENTRY, pool.getvalue())

    def _read_resume_state(self, path: pathlib.Path) -> bool:
        """Restore :meth:`_write_resume_state`'s entries; :return: whether the zip had them"""
        with zipfile.ZipFile(path) as archive:
            if _RESUME_ENTRY not in archive.namelist():
                return False
            state = json.loads(archive.read(_RESUME_ENTRY).decode())
            with np.load(io.BytesIO(archive.read(_RESUME_ARRAYS_ENTRY)), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            if _RESUME_OBJECTS_ENTRY in archive.namelist():  # trusted, as SB3's data entry
                arrays.update(pickle.loads(archive.read(_RESUME_OBJECTS_ENTRY)))
            pool = th.load(
                io.BytesIO(archive.read(_RESUME_POOL_ENTRY)), map_location="cpu", weights_only=True
            )
        if self.replay_buffer is not None and state["replay_buffer"]:
            _load_buffer_state(self.replay_buffer, state["replay_buffer"], arrays)
        self.model_pool.load_ring_state(pool)
        for name, gen in self._generators().items():
            if f"rng/{name}" in arrays:
                gen.set_state(th.from_numpy(arrays[f"rng/{name}"].copy()))
        self.action_space.np_random.bit_generator.state = state["action_space"]
        # the env's episode: start it from the reset that the saved run made (exact), or
        # from the next seed of the stream (the interrupted episode restarts)
        if self.env is not None:
            exact = bool(state["exact"])
            self._restart_episode(self._checkpoints - 1 if exact else self._checkpoints)
            if not exact:
                self._checkpoints += 1
        # global generators last: building the agent above drew from them
        kind, *rest = state["numpy_global"]
        np.random.set_state((kind, arrays["rng/numpy_global"], *rest))  # noqa: NPY002
        th.set_rng_state(th.from_numpy(arrays["rng/torch_global"].copy()))
        random.setstate(_tuples(state["python_random"]))
        self._resumed = True
        return True

    # --- save / load -----------------------------------------------------------------------
    def _dynamics_optimizer_name(self) -> str | None:
        model = self.__dict__.get("dynamics_model")
        if model is None:
            return None
        for name in ("optimizer", "trainer.optimizer"):
            obj: Any = model
            for part in name.split("."):
                obj = getattr(obj, part, None)
            if isinstance(obj, th.optim.Optimizer):
                return f"dynamics_model.{name}"
        return None

    def _int_state_names(self) -> list[str]:
        """Non-float tensors of our modules (elite indices): saved as torch variables, kept out
        of :meth:`get_parameters`."""
        model = self.__dict__.get("dynamics_model")
        if model is None:
            return []
        return [
            f"dynamics_model.{k}"
            for k, v in model.state_dict().items()
            if not v.is_floating_point()
        ]

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "dynamics_model",
            "termination_model",
            "model_pool",
            "_layout",
            "_task",
            "_termination",
            "_rollout_generator",
            "_lens_generator",
            "_action_low",
            "_action_high",
            "run_logger",
            "out_dir",
            "_eval_env",
            "_session_start",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        state_dicts = [*state_dicts, "dynamics_model"]
        optim = self._dynamics_optimizer_name()
        if optim is not None:
            state_dicts.append(optim)
        if self.__dict__.get("termination_model") is not None:
            state_dicts += ["termination_model", "termination_model.optimizer"]
        return state_dicts, [*variables, *self._int_state_names()]

    def get_parameters(self) -> dict[str, dict]:
        """SB3's parameter dicts; only float tensors for the dynamics model (its integer
        elite indices are saved alongside, as a torch variable)."""
        params = super().get_parameters()
        if "dynamics_model" in params:
            params["dynamics_model"] = {
                k: v for k, v in params["dynamics_model"].items() if v.is_floating_point()
            }
        return params

    def set_parameters(
        self,
        load_path_or_dict: str | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """
        Load parameters from a zip file or a dict (see SB3's ``set_parameters``).

        A zip saved by plain ``SAC`` holds no dynamics model: with ``exact_match=True`` it is
        refused with a clear message; with ``exact_match=False`` its policy, critics and
        optimisers warm-start this MBPO agent (the dynamics model keeps its initial weights).
        """
        params = load_path_or_dict
        saved_ints: dict[str, th.Tensor] = {}
        if not isinstance(params, Mapping):
            from stable_baselines3.common.save_util import load_from_zip_file

            _, params, variables = load_from_zip_file(
                load_path_or_dict, device=device, load_data=False
            )
            # the zip's integer model state (elite indices), saved as torch variables
            prefix = "dynamics_model."
            saved_ints = {
                k[len(prefix):]: v for k, v in (variables or {}).items() if k.startswith(prefix)
            }
        if exact_match and "dynamics_model" not in params:
            raise _NotAnMBPOFileError(
                "these parameters have no 'dynamics_model': they were probably saved by plain "
                "SAC, not MBPO. To warm-start MBPO from a SAC agent, call "
                "MBPO('MlpPolicy', env, ...).set_parameters(path, exact_match=False)."
            )
        params = dict(params)
        model = self.__dict__.get("dynamics_model")
        if model is not None and isinstance(params.get("dynamics_model"), Mapping):
            # get_parameters() leaves out the integer elite indices: a zip's come from its
            # torch variables; a dict without them keeps the current ones (load() restores
            # the saved ones from the torch variables)
            current = {k: v for k, v in model.state_dict().items() if not v.is_floating_point()}
            params["dynamics_model"] = {**current, **saved_ints, **params["dynamics_model"]}
        super().set_parameters(params, exact_match=exact_match, device=device)

    # --- atomic save, checked load, safe dynamics-model files --------------------------------
    def save(
        self,
        path: str | os.PathLike[str] | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
        *,
        resume_state: bool = False,
    ) -> None:
        """
        Save the agent to a zip file, atomically (see SB3's ``save``).

        The zip is built in memory and written to a temp file beside ``path``, then renamed:
        a failing write (disk full, a dead run directory) leaves the previous file loadable.
        Besides SB3's entries the zip holds ``dynamics_model_config.json``, the plain
        constructor arguments that :meth:`load_dynamics_model` needs to rebuild the model
        without unpickling anything.

        :param path: Where to save (``.zip`` is appended when there is no suffix), or a
            writable file object
        :param exclude: Parameters to exclude in addition to the default ones
        :param include: Parameters that might be excluded but should be included anyway
        :param resume_state: Also store what a resumed run needs to be the same run (the
            real replay buffer, the model pool, every random generator's state, the env
            reset counter): the run directory's ``agent.zip`` has it
        """
        buf = io.BytesIO()
        super().save(buf, exclude=exclude, include=include)
        with zipfile.ZipFile(buf, mode="a") as archive:
            archive.writestr(_DYNAMICS_CONFIG_ENTRY, json.dumps(self._dynamics_config_or_reason()))
            if resume_state:
                self._write_resume_state(archive)
        if isinstance(path, (str, os.PathLike)):
            target = pathlib.Path(path)
            if target.suffix == "":
                target = target.with_name(target.name + ".zip")  # as SB3 names it
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(target, buf.getvalue())
        else:
            path.write(buf.getvalue())

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMBPO],
        path: str | os.PathLike[str] | io.BufferedIOBase,
        env: GymEnv | str | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMBPO:
        """
        Load an agent saved by :meth:`save` (see SB3's ``load``).

        Warning: like every SB3 zip, the file's ``data`` entry is unpickled and can run code:
        load only files you trust. For the dynamics model alone, :meth:`load_dynamics_model`
        never unpickles.

        The file is checked first, so that a truncated or corrupt zip, a PETS/PILCO
        checkpoint or a zip with missing entries is refused with a message naming the problem
        (:class:`torchrl_mbrl._common.serialization.CheckpointError`).

        :param path: The zip file (``.zip`` may be left out) or a file object
        :param env: The env to run the agent on: a gym env, a VecEnv, or an id (built with
            :func:`torchrl_mbrl.envs.make_env`, as the constructor does)
        :param device: Device to load the agent on
        :param custom_objects: Objects to use instead of the stored ones (see SB3)
        :param print_system_info: Print the saved and current system info
        :param force_reset: Reset the env before training
        :param kwargs: Attributes to change on the loaded agent
        :return: The loaded agent
        """
        out_dir = kwargs.pop("out_dir", None)
        saved: dict[str, Any] = {}
        if isinstance(path, (str, os.PathLike)):
            if pathlib.Path(path).is_dir():  # a run directory: resume it
                out_dir = path if out_dir is None else out_dir
                path = cls.checkpoint_file(path)
            path = _existing_zip_path(path)
            _check_agent_zip(path)
            saved = _zip_plain_data(path)
            if env is None and out_dir is not None:
                env = saved.get("_made_env_id")
                if env is None:
                    raise ValueError(
                        f"{str(path)!r} was trained on an env given as an object: pass env= "
                        "(the same env) to resume it."
                    )
        made_env_id = None
        if isinstance(env, str):
            made_env_id = env
            policy = (saved.get("_config_dict") or {}).get("policy", "MlpPolicy")
            env = _make_env_for(env, policy)
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        if made_env_id is not None:
            model._made_env_id = made_env_id
        model._resumed = isinstance(path, pathlib.Path) and model._read_resume_state(path)
        model._open_run_dir(
            out_dir, model._config_dict, title=f"MBPO {model.env_id} seed {model.seed}",
            rows=model.history,
        )
        return model

    def _dynamics_config(self) -> dict[str, Any]:
        """Plain-data constructor arguments of :attr:`dynamics_model` (raises ``TypeError``)."""
        model = self.dynamics_model
        kwargs = dict(self.ensemble_kwargs)
        task = kwargs.pop("task", self._task)
        cls = type(model)
        return {
            "format": 1,
            "class": f"{cls.__module__}.{cls.__qualname__}",
            "obs_dim": int(self.obs_dim),
            "action_dim": int(self.action_dim),
            "num_members": int(self.num_members),
            "num_elites": int(self.num_elites),
            "learn_reward": True,
            "seed": int(getattr(model, "seed", 0 if self.seed is None else self.seed)),
            "task": None if task is None else str(task.env_id),
            "kwargs": _plain(kwargs, "ensemble_kwargs"),
        }

    def _dynamics_config_or_reason(self) -> dict[str, Any]:
        try:
            return self._dynamics_config()
        except TypeError as err:
            return {"unsupported": str(err)}

    def save_dynamics_model(self, path: str | os.PathLike[str]) -> pathlib.Path:
        """
        Save :attr:`dynamics_model` to a file that loads without unpickling anything.

        The file (``torchrl_mbrl._common.serialization.save_checkpoint``, kind ``"mbpo_dynamics"``)
        holds the
        model's ``state_dict``, its optimiser's state and the plain constructor arguments;
        :meth:`load_dynamics_model` reads it with ``torch.load(..., weights_only=True)``.

        :param path: The file (conventionally ``.pt``), written atomically
        :return: The path written
        """
        state: dict[str, Any] = {
            "config": self._dynamics_config(),
            "state_dict": self.dynamics_model.state_dict(),
        }
        optimizer = getattr(getattr(self.dynamics_model, "trainer", None), "optimizer", None)
        if isinstance(optimizer, th.optim.Optimizer):
            state["optimizer"] = optimizer.state_dict()
        return save_checkpoint(state, path, kind="mbpo_dynamics")

    @staticmethod
    def load_dynamics_model(
        path: str | os.PathLike[str],
        *,
        device: th.device | str = "cpu",
        dynamics_model_class: type | None = None,
    ) -> th.nn.Module:
        """
        Rebuild the dynamics model from a trusted or untrusted file, never unpickling.

        Accepts a file written by :meth:`save_dynamics_model`, or an MBPO zip written by
        :meth:`save`: of the zip only ``dynamics_model_config.json`` (JSON) and the torch
        entries ``dynamics_model*.pth`` (``weights_only=True``) are read, never the pickled
        ``data`` entry. A file holding anything but tensors and plain containers is refused.

        :param path: The ``.pt`` file or the MBPO zip
        :param device: Device of the rebuilt model (default CPU)
        :param dynamics_model_class: The class to rebuild, when the agent used a custom
            ``dynamics_model_class`` (the loader never imports a class named in a file)
        :return: The model (a :class:`torchrl_mbrl.models.DynamicsModel` by default), with
            its weights, normalisation statistics, elites and optimiser state
        """
        path = _existing_zip_path(path)
        state: dict[str, Any]
        if _zip_layout(path) in ("agent", "embedded", "other"):
            state = _read_zip_dynamics(path)
        else:
            state = load_checkpoint(path, kind="mbpo_dynamics", loader="MBPO.load_dynamics_model")
        config = state.get("config")
        if not isinstance(config, dict) or "unsupported" in config:
            reason = config.get("unsupported") if isinstance(config, dict) else "missing"
            raise CheckpointError(
                f"{str(path)!r} has no plain-data dynamics-model config ({reason}); load the "
                "agent with MBPO.load (trusted files only) and save_dynamics_model again."
            )
        if dynamics_model_class is None:
            from torchrl_mbrl.models.dynamics import DynamicsModel

            dynamics_model_class = DynamicsModel
        expected = f"{dynamics_model_class.__module__}.{dynamics_model_class.__qualname__}"
        if config.get("class") != expected:
            raise CheckpointError(
                f"{str(path)!r} holds a {config.get('class')} model; pass "
                f"dynamics_model_class={str(config.get('class')).rsplit('.', 1)[-1]} to rebuild it "
                "(the loader never imports classes named in a file)."
            )
        task = None
        if config.get("task") is not None:
            from torchrl_mbrl.envs.tasks import get_task

            try:
                task = get_task(config["task"])
            except KeyError as err:
                raise CheckpointError(
                    f"{str(path)!r} was saved with the Task of {config['task']!r}, which is not "
                    "registered here: call torchrl_mbrl.envs.register_task first."
                ) from err
        try:
            model = dynamics_model_class(
                config["obs_dim"],
                config["action_dim"],
                num_members=config["num_members"],
                num_elites=config["num_elites"],
                learn_reward=config["learn_reward"],
                device=device,
                seed=config["seed"],
                task=task,
                **_unplain(config["kwargs"]),
            )
            model.load_state_dict(state["state_dict"])
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise CheckpointError(
                f"{str(path)!r}: its dynamics-model config or weights do not fit together "
                f"({type(err).__name__}: {err})"
            ) from err
        optimizer = getattr(getattr(model, "trainer", None), "optimizer", None)
        if state.get("optimizer") is not None and isinstance(optimizer, th.optim.Optimizer):
            optimizer.load_state_dict(state["optimizer"])
        return model


# --- mbrl train mbpo ---------------------------------------------------------------------------
def _cli_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--algo", choices=("mbpo", "sac"), default=None,
        help="sac: the SAC baseline (no model; real data only) with the same config, rows and "
        "run directory (default mbpo)",
    )  # fmt: skip
    parser.add_argument("--verbose", type=int, default=0, help="SB3's verbosity (stdout logs)")


def _sb3_logs(agent: MBPO, run_dir: pathlib.Path, verbose: int) -> MBPO:
    from stable_baselines3.common.logger import configure

    agent.verbose = verbose
    agent.set_logger(configure(str(run_dir / "sb3"), ["stdout", "csv"] if verbose else ["csv"]))
    return agent


def _cli_build(args: argparse.Namespace, config: MBPOConfig, out: pathlib.Path) -> MBPO:
    if config.steps_below_one_epoch:  # no evaluation row, curve or summary return
        raise SystemExit(
            f"mbrl train mbpo: --steps {config.steps} is less than one epoch (--epoch-length "
            f"{config.epoch_length}), so the run would log no evaluation row; pass "
            f"--epoch-length {config.steps} (or fewer) or more --steps."
        )
    if args.algo == "sac":
        config = config.replace(model_based=False)
    agent = MBPO(
        config.policy, args.env, config=config, seed=args.seed, device=args.device or "cpu",
        out_dir=out,
    )  # fmt: skip
    return _sb3_logs(agent, out, args.verbose)


def _cli_resume(args: argparse.Namespace, run_dir: pathlib.Path) -> MBPO:
    if args.algo is not None:
        raise SystemExit("mbrl train mbpo: --resume continues the saved run; drop --algo.")
    agent = MBPO.load(run_dir, device=args.device or "cpu")
    if getattr(args, "progress", None) is not None:
        agent._config_dict = agent.config.replace(progress=args.progress).to_dict()
    return _sb3_logs(agent, run_dir, args.verbose)


def _cli_report(agent: MBPO) -> None:
    print(json.dumps(agent.summary()))


def cli_main(argv: Sequence[str] | None = None) -> int:
    """
    ``mbrl train mbpo``: train MBPO (or ``--algo sac``, the SAC baseline) into a run directory.

    The flags are :class:`MBPOConfig`'s fields (``mbrl train mbpo --help``) plus the shared
    ``--env --seed --out --device --threads --resume``; ``--env ID`` starts from the env's
    preset, as ``MBPO(policy, "ID")`` does. The run directory (default
    ``runs/mbpo/<env>-s<seed>``) holds ``config.json``, ``progress.csv``/``progress.json``
    (one row per epoch), ``learning_curve.png``, ``summary.json``, the checkpoint
    ``agent.zip`` and SB3's own logs under ``sb3/``; ``--resume RUN_DIR`` continues it.

    :param argv: The arguments after ``mbrl train mbpo``
    :return: The exit code
    """
    return train_cli(
        argv,
        prog="mbrl train mbpo",
        description="Train MBPO (a stable-baselines3 SAC subclass) into a run directory.",
        config_cls=MBPOConfig,
        default_env="InvertedPendulum-v5",
        budget_field="steps",
        build=_cli_build,
        resume=_cli_resume,
        learn=lambda agent, n: agent.learn(n, progress_bar=agent.config.progress),
        extra_arguments=_cli_arguments,
        report=_cli_report,
    )


# --- helpers ---------------------------------------------------------------------------------
_DYNAMICS_CONFIG_ENTRY = "dynamics_model_config.json"
_SB3_ENTRIES = ("data", "policy.pth", "pytorch_variables.pth")


def _plain(value: Any, where: str) -> Any:
    """``value`` as JSON data (tuples -> lists, ``torch.dtype`` tagged); else ``TypeError``."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, th.dtype):
        return {"__torch_dtype__": str(value).removeprefix("torch.")}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping) and all(isinstance(k, str) for k in value):
        return {k: _plain(v, f"{where}[{k!r}]") for k, v in value.items()}
    raise TypeError(
        f"{where} is a {type(value).__name__}, not plain data: the dynamics model's "
        "constructor arguments cannot be stored safely"
    )


def _unplain(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__torch_dtype__"}:
            dtype = getattr(th, str(value["__torch_dtype__"]), None)
            if not isinstance(dtype, th.dtype):
                raise ValueError(f"unknown torch dtype {value['__torch_dtype__']!r}")
            return dtype
        return {k: _unplain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_unplain(v) for v in value]
    return value


def _existing_zip_path(path: str | os.PathLike[str]) -> pathlib.Path:
    """``path``, or ``path.zip`` when only that exists (as SB3's loader resolves it)."""
    path = pathlib.Path(path)
    if not path.exists() and path.suffix == "":
        with_zip = path.with_name(path.name + ".zip")
        if with_zip.exists():
            return with_zip
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {str(path)!r}")
    return path


def _zip_layout(path: pathlib.Path) -> str:
    """``"agent"`` (SB3's ``data`` entry), ``"torch"`` (a ``torch.save`` archive), ``"embedded"``
    (only an archive inside the file was found: the outer zip lost its end, i.e. truncated),
    ``"other"`` (another zip) or ``"none"`` (not a readable zip)."""
    try:
        with zipfile.ZipFile(path) as archive:
            infos = archive.infolist()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError):
        return "none"
    # ZipFile locates the last end-of-archive record; when the file was cut inside one of its
    # .pth entries (themselves zips), that is the inner archive's, which starts mid-file
    if infos and min(info.header_offset for info in infos) > 0:
        return "embedded"
    names = {info.filename for info in infos}
    if "data" in names:
        return "agent"
    if any(name.endswith("/data.pkl") for name in names):
        return "torch"
    return "other"


def _torch_archive_message(path: pathlib.Path) -> str:
    found = checkpoint_kind(path)
    if found is None:
        return (
            f"{str(path)!r} is a PyTorch file, not an MBPO zip written by MBPO.save; "
            "load it with the loader that wrote it."
        )
    kind, loader = found
    name = {"pets": "PETS", "pilco": "PILCO", "mbpo_dynamics": "MBPO dynamics-model"}.get(
        kind, kind
    )
    return f"{str(path)!r} is not an MBPO zip: this is a {name} file, use {loader}."


def _check_agent_zip(path: pathlib.Path) -> None:
    """Raise ``CheckpointError`` naming what is wrong with an agent zip, before SB3 reads it."""
    size = path.stat().st_size
    layout = _zip_layout(path)
    if layout == "torch":
        raise CheckpointError(_torch_archive_message(path))
    if layout in ("none", "embedded"):
        raise CheckpointError(
            f"{str(path)!r} is truncated or corrupt ({size} bytes): its zip directory is "
            "missing, so it is not a readable zip archive."
        )
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            damaged = archive.testzip()
            if damaged is not None:
                raise CheckpointError(
                    f"{str(path)!r} is truncated or corrupt ({size} bytes): zip entry "
                    f"{damaged!r} fails its CRC check."
                )
            missing = [entry for entry in _SB3_ENTRIES if entry not in names]
            if not missing and "dynamics_model.pth" not in names:
                # plain SAC zips lack it too: those get SB3's load and MBPO's own message
                if "rollout_schedule" in json.loads(archive.read("data").decode()):
                    missing.append("dynamics_model.pth")
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError) as err:
        raise CheckpointError(
            f"{str(path)!r} is truncated or corrupt ({size} bytes; reading the zip: {err})."
        ) from err
    if missing:
        raise CheckpointError(
            f"{str(path)!r} is truncated or corrupt ({size} bytes): zip entry "
            f"{missing[0]!r} missing (an MBPO zip holds {', '.join(_SB3_ENTRIES)} and "
            "dynamics_model.pth)."
        )


def _read_zip_dynamics(path: pathlib.Path) -> dict[str, Any]:
    """The dynamics-model config and tensors of an agent zip; never reads its ``data``."""
    _check_agent_zip(path)
    state: dict[str, Any] = {}
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            if _DYNAMICS_CONFIG_ENTRY not in names:
                raise CheckpointError(
                    f"{str(path)!r} has no {_DYNAMICS_CONFIG_ENTRY!r} entry (saved by plain SAC "
                    "or before it existed); load the agent with MBPO.load (trusted files only) "
                    "and call save_dynamics_model."
                )
            state["config"] = json.loads(archive.read(_DYNAMICS_CONFIG_ENTRY).decode())
            for key, entry in (
                ("state_dict", "dynamics_model.pth"),
                ("optimizer", "dynamics_model.trainer.optimizer.pth"),
            ):
                if entry in names:
                    with archive.open(entry) as f:
                        state[key] = th.load(
                            io.BytesIO(f.read()), map_location="cpu", weights_only=True
                        )
            if "state_dict" in state and "pytorch_variables.pth" in names:
                # the integer state (elite indices) is kept out of get_parameters() and saved
                # among SB3's torch variables as "dynamics_model.<key>"
                with archive.open("pytorch_variables.pth") as f:
                    variables = th.load(
                        io.BytesIO(f.read()), map_location="cpu", weights_only=True
                    )
                prefix = "dynamics_model."
                state["state_dict"].update(
                    {k[len(prefix):]: v for k, v in variables.items() if k.startswith(prefix)}
                )
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"{str(path)!r} holds objects that safe loading refuses (it may run code) in its "
            f"dynamics-model entries ({err})"
        ) from err
    return state


_RESUME_ENTRY = "resume_state.json"
_RESUME_ARRAYS_ENTRY = "resume_arrays.npz"
_RESUME_POOL_ENTRY = "resume_model_pool.pt"  # not .pth: SB3's loader reads those as params
_RESUME_OBJECTS_ENTRY = "resume_objects.pkl"


def _py(value: Any) -> Any:
    """JSON-able copy of ``value`` (tuples -> lists, numpy scalars -> Python)."""
    if isinstance(value, (tuple, list)):
        return [_py(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _tuples(value: Any) -> Any:
    """Inverse of :func:`_py` for ``random.getstate()`` (nested lists -> tuples)."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def _buffer_state(rb: ReplayBuffer, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """The filled part of an SB3 replay buffer (any subclass: its array attributes whose first
    axis is the buffer's, other arrays whole, plain scalars), arrays into ``arrays``."""
    upper = rb.buffer_size if rb.full else rb.pos
    scalars: dict[str, Any] = {}
    for name, value in vars(rb).items():
        items = value.items() if isinstance(value, dict) else [(None, value)]
        for key, arr in items:
            if isinstance(arr, np.ndarray):
                cut = arr.ndim > 0 and arr.shape[0] == rb.buffer_size
                entry = f"rb/{name}" if key is None else f"rb/{name}/{key}"
                arrays[entry] = arr[:upper] if cut else arr
                scalars.setdefault("_arrays", []).append([name, key, cut])
        if isinstance(value, (bool, int, float)) and not isinstance(value, np.generic):
            scalars[name] = value
    return scalars


def _load_buffer_state(rb: ReplayBuffer, state: dict[str, Any], arrays: dict[str, Any]) -> None:
    for name, key, cut in state.get("_arrays", []):
        saved = arrays[f"rb/{name}" if key is None else f"rb/{name}/{key}"]
        target = getattr(rb, name) if key is None else getattr(rb, name)[key]
        if cut:
            target[: len(saved)] = saved
        else:
            target[...] = saved
    for name, value in state.items():
        if name != "_arrays":
            setattr(rb, name, value)


def _zip_plain_data(path: pathlib.Path) -> dict[str, Any]:
    """The plain (JSON, not pickled) values of an agent zip's ``data`` entry."""
    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data").decode())
    return {
        k: v for k, v in data.items() if not (isinstance(v, dict) and ":serialized:" in v)
    }


def _make_env_for(env_id: str, policy: Any) -> Any:
    """The env ``MBPO(policy, env_id)`` builds (goal dicts kept for ``MultiInputPolicy``)."""
    from torchrl_mbrl.envs.wrappers import FlattenGoalObservation, make_env

    env = make_env(env_id)
    multi = policy == "MultiInputPolicy" or getattr(policy, "__name__", "") == "MultiInputPolicy"
    if multi and isinstance(env, FlattenGoalObservation):
        env = env.env
    return env


def _check_schedule(schedule: Sequence[int] | int) -> tuple[int, int, int, int]:
    if isinstance(schedule, numbers.Integral):
        schedule = (int(schedule),)
    schedule = tuple(int(v) for v in schedule)
    if len(schedule) == 1:
        schedule = (0, 1, schedule[0], schedule[0])
    if len(schedule) != 4:
        raise ValueError(
            "rollout_schedule must be (min_epoch, max_epoch, min_length, max_length) or an int, "
            f"got {schedule}."
        )
    min_epoch, max_epoch, min_len, max_len = schedule
    if min_len < 1 or max_len < min_len or max_epoch < min_epoch:
        raise ValueError(
            "rollout_schedule needs 1 <= min_length <= max_length and min_epoch <= max_epoch, "
            f"got {schedule}."
        )
    return schedule  # type: ignore[return-value]


#: MBPO's own random streams, each seeded from ``spawn_seeds(seed, _STREAMS)`` (append only).
_STREAMS = ("rollout", "dynamics", "termination", "evaluation", "episode_resets", "lenses")


def _stream_seeds(seed: int | None) -> dict[str, int]:
    """One seed per stream of :data:`_STREAMS`; ``seed=None`` draws the root from the OS once
    (saved with the agent, so a resumed run keeps its streams)."""
    root = int(np.random.SeedSequence().entropy % 2**63) if seed is None else int(seed)
    return {k: int(v) for k, v in spawn_seeds(root, _STREAMS).items()}  # type: ignore[arg-type]


def _gym_env_id(env: Any) -> str | None:
    """The id of a gymnasium env's (or a VecEnv's first env's) spec, else ``None``."""
    if isinstance(env, VecEnv):
        return _env_id(env)
    return getattr(getattr(env, "spec", None), "id", None)


def _has_compute_reward(env: VecEnv) -> bool:
    try:
        return bool(env.has_attr("compute_reward"))
    except (AttributeError, IndexError):
        return False


def _env_id(env: VecEnv) -> str | None:
    try:
        spec = env.get_attr("spec", indices=[0])[0]
    except (AttributeError, IndexError):
        return None
    return getattr(spec, "id", None)
