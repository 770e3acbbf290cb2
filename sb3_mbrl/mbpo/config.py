"""MBPO's configuration: one dataclass holding every default (MBPO's, the ensemble's, SAC's)."""

from __future__ import annotations

import dataclasses
import numbers
import warnings
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import numpy as np

from sb3_mbrl.buffers import MixedReplayBuffer
from sb3_mbrl.mbpo.schedule import check_schedule
from torchrl_mbrl._common.config import Config, option, spawn_seeds
from torchrl_mbrl.models.config import EnsembleConfig

__all__ = ["STREAMS", "MBPOConfig", "SACOptions", "resolve_config", "stream_seeds"]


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
    fused_update: bool = option(
        True,
        help="run SAC's update fused (sb3_mbrl.sac_update.FusedSACUpdate: SB3's math in fewer "
        "passes; gSDE and feature extractors with parameters use SB3's step)",
    )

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
      100,000 branches per refit, 5,000 exploration steps, fits to early stopping, the
      holdout checked every 20 minibatches);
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
        # The MBPO authors' Hopper config (jannerm/mbpo examples/config/hopper/0.py and the
        # base config): rollout schedule [20, 150, 1, 15], 20 updates per step, 100,000
        # branches per refit every 250 steps, 1 epoch of branches retained, real ratio 0.05,
        # 5,000 random steps, 125 epochs of 1,000 steps, a 7 x 4 x 200 ensemble (5 elites)
        # trained to early stopping with no epoch cap of its own. The authors stop after 5
        # epochs without a holdout improvement; here the holdout is checked every 20
        # minibatches and a fit stops after 10 checks without one (eval_every): on 25,000
        # Hopper rows a warm refit took 740 steps instead of 1,760 (per-epoch checks,
        # patience 10) at a better test NLL (-5.046 vs -4.981; cold fit -4.961),
        # examples/benchmarks/results/mbpo_cost.md.
        "Hopper-v5": {
            "steps": 125_000, "learning_starts": 5000, "rollout_batch_size": 100_000,
            "eval_every": 20, "small_data_scaling": False,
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
        check_schedule(self.rollout_schedule)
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



def from_ensemble_kwargs(ensemble_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Flat config overrides for the deprecated ``ensemble_kwargs=`` dict."""
    warnings.warn(
        "MBPO(ensemble_kwargs=...) is deprecated: pass hidden_sizes=, max_epochs=, "
        "trainer_kwargs= (MBPOConfig.model) and dynamics_kwargs= for other DynamicsModel "
        "keywords.",
        DeprecationWarning,
        stacklevel=4,  # the caller of MBPO(...), through resolve_config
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


def resolve_config(
    config: MBPOConfig | None,
    env_id: str | None,
    policy: Any,
    sac_args: Mapping[str, Any],
    overrides: Mapping[str, Any],
    *,
    ensemble_kwargs: Mapping[str, Any] | None = None,
    policy_kwargs: dict[str, Any] | None = None,
    replay_buffer_class: type | None = None,
    replay_buffer_kwargs: dict[str, Any] | None = None,
) -> tuple[MBPOConfig, dict[str, Any]]:
    """
    The agent's config and SAC's keyword arguments, from :class:`MBPO`'s constructor arguments.

    The config is ``config`` (default: the env id's preset, else the defaults) with the SAC
    arguments given (not ``None``) and the flat ``overrides`` applied; SAC's keyword arguments
    are the config's (:meth:`SACOptions.sac_kwargs`) with the SAC arguments that are no config
    values (a learning-rate schedule, ``policy_kwargs``, the real buffer's class and kwargs).

    :param config: The config given to the constructor, if any
    :param env_id: The env's id (selects the preset)
    :param policy: The policy argument (its name is the config's ``policy``)
    :param sac_args: SAC's arguments that the config holds (``None``: the config's value)
    :param overrides: :class:`MBPOConfig` fields by their flat names
    :param ensemble_kwargs: Deprecated ``ensemble_kwargs=``
    :param policy_kwargs: As SAC (its ``net_arch`` wins over the config's)
    :param replay_buffer_class: As SAC
    :param replay_buffer_kwargs: As SAC
    :return: ``(config, sac_kwargs)``
    """
    sac_args = dict(sac_args)
    overrides = dict(overrides)
    direct: dict[str, Any] = {}  # SAC arguments that are no config values (schedules)
    if callable(sac_args.get("learning_rate")):
        direct["learning_rate"] = sac_args.pop("learning_rate")
    if sac_args.get("target_entropy") == "auto":
        sac_args["target_entropy"] = None
        overrides.setdefault("target_entropy", None)
    overrides = {**{k: v for k, v in sac_args.items() if v is not None}, **overrides}
    if ensemble_kwargs is not None:
        overrides = {**from_ensemble_kwargs(ensemble_kwargs), **overrides}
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
    sac_kwargs = {**cfg.sac.sac_kwargs(), **direct}
    if policy_kwargs is not None:
        sac_kwargs["policy_kwargs"] = {**sac_kwargs.get("policy_kwargs", {}), **policy_kwargs}
    if replay_buffer_class is not None:
        sac_kwargs["replay_buffer_class"] = replay_buffer_class
        sac_kwargs.pop("replay_buffer_kwargs", None)
    if replay_buffer_kwargs is not None:
        sac_kwargs["replay_buffer_kwargs"] = replay_buffer_kwargs
    if replay_buffer_class is MixedReplayBuffer:
        warnings.warn(
            "replay_buffer_class=MixedReplayBuffer is deprecated: MBPO now composes the model "
            "pool with the real buffer SAC would build; leave replay_buffer_class unset.",
            DeprecationWarning,
            stacklevel=3,
        )
        sac_kwargs.pop("replay_buffer_class")
        rb_kwargs = dict(sac_kwargs.pop("replay_buffer_kwargs", None) or {})
        rb_kwargs.pop("model_buffer_size", None)
        cfg = cfg.replace(real_ratio=float(rb_kwargs.pop("real_ratio", cfg.real_ratio)))
        if rb_kwargs:
            sac_kwargs["replay_buffer_kwargs"] = rb_kwargs
    return cfg, sac_kwargs


#: MBPO's own random streams, each seeded from ``spawn_seeds(seed, STREAMS)`` (append only).
STREAMS = ("rollout", "dynamics", "termination", "evaluation", "episode_resets", "lenses")


def stream_seeds(seed: int | None) -> dict[str, int]:
    """One seed per stream of :data:`STREAMS`; ``seed=None`` draws the root from the OS once
    (saved with the agent, so a resumed run keeps its streams)."""
    root = int(np.random.SeedSequence().entropy % 2**63) if seed is None else int(seed)
    return {k: int(v) for k, v in spawn_seeds(root, STREAMS).items()}  # type: ignore[arg-type]
