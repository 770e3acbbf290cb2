"""MBPO: Model-Based Policy Optimization as a drop-in stable-baselines3 ``SAC``."""

from __future__ import annotations

import logging
import math
import numbers
import os
import time
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.sac.policies import SACPolicy

from sb3_mbrl.buffers import MixedReplayBuffer, ModelPool, num_real, real_transitions
from sb3_mbrl.mbpo.config import MBPOConfig, resolve_config, stream_seeds
from sb3_mbrl.mbpo.envs import gym_env_id, has_compute_reward, make_env_for, vec_env_id
from sb3_mbrl.mbpo.epochs import EpochLogMixin
from sb3_mbrl.mbpo.guard import NonFiniteGuardMixin
from sb3_mbrl.mbpo.lenses import LensMixin
from sb3_mbrl.mbpo.models import ModelMixin
from sb3_mbrl.mbpo.obs_layout import ObsLayout
from sb3_mbrl.mbpo.persistence import PersistenceMixin
from sb3_mbrl.mbpo.resume import ResumeStateMixin
from sb3_mbrl.mbpo.schedule import ScheduleMixin
from sb3_mbrl.sac_update import EagerSACUpdate, FusedSACUpdate
from torchrl_mbrl.envs.tasks import Task
from torchrl_mbrl.models.branches import Termination
from torchrl_mbrl.runs.run_dir import RunDirMixin

__all__ = ["MBPO"]

_LOG = logging.getLogger("sb3_mbrl.mbpo")

class MBPO(
    ModelMixin, ScheduleMixin, NonFiniteGuardMixin, LensMixin, EpochLogMixin,
    ResumeStateMixin, PersistenceMixin, RunDirMixin, SAC,
):  # fmt: skip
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
       (:class:`MixedReplayBuffer`); :meth:`train` runs SAC's updates on those minibatches.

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

    Observations: the policy sees the env's own observation. An id is built with gymnasium's
    standard observation, the one ``SAC(policy, env_id)`` sees (HalfCheetah-v5 17 dims, not the
    18 of :func:`torchrl_mbrl.envs.make_env`, which keeps the root ``x`` for a known reward
    that MBPO does not use: it learns the reward).

    Termination of model transitions: ``termination_fn`` if given, else the registered
    :class:`torchrl_mbrl.envs.Task` of the env's id (over the observation the env has:
    :func:`torchrl_mbrl.envs.task_for_observation`), else (EXTENSION, NOT ORIGINAL MBPO, whose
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
    ``MBPO.load(run_dir).learn(n)`` continues the run (see :meth:`learn`). A directory that
    already holds a run is refused
    (:class:`~torchrl_mbrl.runs.guard.RunDirectoryExistsError`, nothing in it touched) unless
    ``overwrite=True``; :meth:`from_config` builds an agent from a config alone. Random streams:
    SB3 seeds its own (``set_random_seed``, as SAC); MBPO's branch sampling, dynamics model,
    termination model, evaluation episodes and episode resets each get a seed of
    ``spawn_seeds(seed, ...)``.

    :param policy: The policy model to use (``"MlpPolicy"``, ``"MultiInputPolicy"`` or a
        ``SACPolicy`` subclass)
    :param env: The environment to learn from (a gym env, a VecEnv, or an id; ids are built
        with :func:`torchrl_mbrl.envs.make_env` without the task's make kwargs, i.e. with
        gymnasium's standard observation, goal dicts flattened unless the policy is
        ``"MultiInputPolicy"``)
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
    :param overwrite: Replace a run already in ``out_dir`` (default False: refused). Not
        saved with the agent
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
        >>> agent.config.model.num_members, agent.gradient_steps, agent.config.rollout_schedule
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
        overwrite: bool = False,
        termination_fn: Termination | Task | None = None,
        dynamics_model_class: type | None = None,
        ensemble_kwargs: dict[str, Any] | None = None,
        **overrides: Any,
    ) -> None:
        made_env_id: str | None = None
        if isinstance(env, str):
            made_env_id, env = env, make_env_for(env, policy)
        env_id = made_env_id or gym_env_id(env)
        # -- the config: the env id's preset (or the defaults), then what the caller set; the
        # one place MBPO's options live (read as self.config.x)
        sac_args = {
            "learning_rate": learning_rate, "buffer_size": buffer_size,
            "learning_starts": learning_starts, "batch_size": batch_size, "tau": tau,
            "gamma": gamma, "gradient_steps": gradient_steps, "target_entropy": target_entropy,
        }  # fmt: skip
        self.config, sac_kwargs = resolve_config(
            config, env_id, policy, sac_args, overrides, ensemble_kwargs=ensemble_kwargs,
            policy_kwargs=policy_kwargs, replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
        )  # fmt: skip
        self.termination_fn = termination_fn
        self.dynamics_model_class = dynamics_model_class
        self.nonfinite_dropped = 0  # real transitions dropped (on_nonfinite="drop")
        self.nonfinite_actions_replaced = 0
        self.obs_keys: list[str] | None = None
        self._goal_reward: bool | None = None
        self._env_id: str | None = env_id
        self._made_env_id = made_env_id  # evaluation envs and load(run_dir) rebuild from it
        self._made_env_observation = "standard"  # which observation (make_env_for) it has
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
        self._stream_seeds = stream_seeds(seed)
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
            self._layout = ObsLayout(self.observation_space)
        if self.env is not None and self._env_id is None:
            self._env_id = vec_env_id(self.env)
        name = "MBPO" if self.config.model_based else "SAC (MBPO's baseline)"
        self._open_run_dir(
            out_dir, self.config.to_dict(), title=f"{name} {env_id} seed {seed}",
            overwrite=overwrite,
        )  # fmt: skip
        if _init_setup_model:
            self._setup_model()

    @classmethod
    def from_config(
        cls,
        env: GymEnv | str,
        config: MBPOConfig,
        *,
        seed: int | None = None,
        device: th.device | str = "cpu",
        out_dir: str | os.PathLike[str] | None = None,
        overwrite: bool = False,
    ) -> MBPO:
        """
        A fresh agent with every option from ``config`` (its ``policy`` included): what
        ``mbrl train mbpo`` and a sweep trial build.

        :param env: The environment (a gym env, a VecEnv, or an id)
        :param config: The :class:`MBPOConfig`
        :param seed: The root seed
        :param device: The torch device (default CPU)
        :param out_dir: Run directory to write (default: none)
        :param overwrite: Replace a run already in ``out_dir`` (default False: refused)
        :return: The agent
        """
        return cls(
            config.policy, env, config=config, seed=seed, device=device, out_dir=out_dir,
            overwrite=overwrite,
        )  # fmt: skip

    # --- setup -----------------------------------------------------------------------------
    def _setup_model(self) -> None:
        self._adopt_saved_config()
        layout = ObsLayout(self.observation_space)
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
                layout.is_goal and self.env is not None and has_compute_reward(self.env)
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

    config: MBPOConfig
    """The resolved :class:`MBPOConfig`: every option of this agent (``config.json`` of a run
    directory; saved in the zip and restored by :meth:`load`)."""

    @property
    def env_id(self) -> str | None:
        """The env's id (``None`` when the env has no spec)."""
        return self._env_id

    @property
    def budget_done(self) -> int:
        """Env steps run so far (:attr:`num_timesteps`)."""
        return int(self.num_timesteps)

    @property
    def mixed_buffer(self) -> MixedReplayBuffer:
        """The real replay buffer and :attr:`model_pool` as one sampler (what SAC trains on)."""
        real = self.replay_buffer
        return MixedReplayBuffer(real, self.model_pool, self.config.real_ratio, self.gamma)  # type: ignore[arg-type]

    # --- real data -------------------------------------------------------------------------
    def _num_real(self) -> int:
        return num_real(self.replay_buffer)

    def real_transitions(
        self, steps: int | None = None
    ) -> tuple[Any, np.ndarray, Any, np.ndarray, np.ndarray]:
        """
        The stored real transitions, flattened over envs (see
        :func:`sb3_mbrl.buffers.real_transitions`).

        :param steps: Only the newest this many env steps (default: all)
        :return: ``(obs, action, next_obs, reward [N], terminated [N])``: observations
            ``[N, *obs_shape]`` (a dict of them for Dict spaces), actions ``[N, a]`` in the
            [-1, 1] scale, ``terminated = dones * (1 - timeouts)`` (truncations are not
            terminations)
        """
        assert self.replay_buffer is not None
        return real_transitions(self.replay_buffer, steps)

    # --- training --------------------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """
        Refit the model and refresh the model pool when due, then run ``gradient_steps`` SAC
        updates on minibatches of :attr:`mixed_buffer` (the SAC baseline,
        ``model_based=False``: of the real buffer).

        :param gradient_steps: SAC updates of this round (scaled by the small-data rule)
        :param batch_size: Rows of each minibatch
        """
        if not self.config.model_based:  # the SAC baseline
            self._sac_updates(gradient_steps, batch_size, self.replay_buffer)  # type: ignore[arg-type]
            return
        last = self._last_model_train_step
        due = last is None or self.num_timesteps - last >= int(self.config.model_train_freq)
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
        gradient_steps = self.effective_gradient_steps(gradient_steps, self._num_real())
        self._sac_updates(gradient_steps, batch_size, self.mixed_buffer)

    def _sac_updates(
        self, gradient_steps: int, batch_size: int, buffer: ReplayBuffer | MixedReplayBuffer
    ) -> None:
        # SAC's update (stable-baselines3 2.9's SAC.train: the same math, order and draws) on
        # minibatches of `buffer`: fused where it applies, else as SB3 writes it
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        env = self._vec_normalize_env
        logs = self._sac_update().run(lambda: buffer.sample(batch_size, env=env), gradient_steps)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, value in logs.items():
            self.logger.record(f"train/{key}", value)

    def _sac_update(self) -> FusedSACUpdate | EagerSACUpdate:
        """SAC's step: fused (``config.sac.fused_update``) where it applies, else SB3's;
        decided once per setting (``_sac_step`` is not saved: a loaded agent decides anew)."""
        wanted = bool(self.config.sac.fused_update)
        cached = self.__dict__.get("_sac_step")
        if cached is not None and cached[0] == wanted and cached[1].model is self:
            return cached[1]
        fused = wanted and FusedSACUpdate.unsupported(self) is None
        update = FusedSACUpdate(self) if fused else EagerSACUpdate(self)
        self._sac_step = (wanted, update)
        return update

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
            if self.config.lenses:
                lens_start = time.perf_counter()
                lens = self.lens_metrics(fresh_steps)
                self._record("lens_time_s", time.perf_counter() - lens_start)
        obs, act, nxt, rew, done = self.real_transitions()
        if act.shape[0] < 2:
            raise ValueError("MBPO needs at least 2 real transitions before fitting the model.")
        layout = self._layout
        fit_kwargs = dict(self.config.model_fit_kwargs)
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
        if self.config.lenses:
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
