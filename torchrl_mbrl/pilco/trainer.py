"""The PILCO trainer: GP dynamics, analytic policy evaluation and gradient-based policy search.

Per trial (Deisenroth & Rasmussen, 2011):

1. fit the GP (:class:`~torchrl_mbrl.pilco.GPDynamics`) on all transitions so far, inputs
   ``[state (angles as sin/cos), action]``, targets the state increments;
2. improve the policy: minimise the summed expected cost ``J = sum_t E[c(x_t)]`` of the
   Gaussian state distribution propagated through controller and GP by moment matching
   (:func:`~torchrl_mbrl.pilco.propagate`), by its autograd gradient (L-BFGS or Adam);
3. run the policy on the real env once and add its transitions to the data.

Every default lives in :class:`PILCOConfig`; ``mbrl train pilco`` (:func:`cli_main`) builds its
flags from it.

Note:
    ``J`` is an approximation, not an exact expectation: each step projects the state
    distribution onto a Gaussian, and the rollout treats model uncertainty as independent
    between steps (no temporal correlation), which can underestimate it. The learning curve
    therefore shows the predicted cost (with a one-std band) next to the realised one.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from torchrl_mbrl._common.config import spawn_seeds
from torchrl_mbrl._common.lazy import lazy_exports
from torchrl_mbrl._common.nonfinite import NonFiniteError, OnNonFinite, check_transition
from torchrl_mbrl.diagnostics.lenses import DecisionEvidence, lens_row
from torchrl_mbrl.diagnostics.probes import (
    FreshPrediction,
    path_open_loop_metrics,
    spread_score,
)
from torchrl_mbrl.pilco.config import DEFAULT_ENV, SEED_STREAMS, PILCOConfig
from torchrl_mbrl.pilco.controllers import CachesWeights, LinearController, RBFController
from torchrl_mbrl.pilco.gp import GPDynamics
from torchrl_mbrl.pilco.persistence import PILCOCheckpoint
from torchrl_mbrl.pilco.propagation import augment_angles, augmented_input_indices, propagate
from torchrl_mbrl.pilco.setups import PILCOSetup, get_setup

if TYPE_CHECKING:
    from tqdm import tqdm

    from torchrl_mbrl.pilco.cli import cli_main

__all__ = ["DEFAULT_ENV", "PILCO", "SEED_STREAMS", "PILCOConfig", "cli_main"]

#: the dtype of every PILCO tensor (GP, controller, cost, moments)
F64 = torch.float64

# cli_main lives in pilco/cli.py (above the trainer); this path keeps importing it
__getattr__, __dir__ = lazy_exports(__name__, {"cli_main": "torchrl_mbrl.pilco.cli"}, globals())


def _wrap_angle(x: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(x), np.cos(x))


class PILCO(PILCOCheckpoint):
    """PILCO: probabilistic inference for learning control, as a standalone trainer.

    Args:
        env (str or gym.Env): an env id with a PILCO setup (``mbrl/CartPoleSwingUp-v0``,
            ``Pendulum-v1``; see :func:`~torchrl_mbrl.pilco.setups.get_setup`) or an env
            together with ``setup=``.
        config (PILCOConfig, optional): the run's settings (default
            ``PILCOConfig.for_env(env_id)``: the id's preset, else the defaults).

    Keyword Args:
        seed (int, optional): the run's seed; :func:`~torchrl_mbrl._common.config.spawn_seeds`
            derives independent streams from it for the env's resets, the action space, the
            random rollouts' actions, the controller's initial parameters, the GP's subset
            draws and the optimiser restarts. The same seed gives the same run on CPU.
        device (str or torch.device): where the GP, controller and cost live (default CPU).
        out_dir (str or Path, optional): run directory: ``config.json`` (the config's dict),
            ``progress.csv`` / ``.json``, ``learning_curve.png``, and ``agent.pt`` with
            ``summary.json`` after every trial (trial 0 included); nothing is written without
            it. Every file is written atomically, and the directory's writability is checked
            before every trial. ``PILCO.load(out_dir)`` resumes the run; a fresh run into a
            directory that already holds one is refused unless ``overwrite``.
        setup (PILCOSetup, optional): overrides the built-in setup of the id.
        overwrite (bool): replace the run already in ``out_dir`` (its files are removed);
            default ``False``: such a directory is refused with
            :class:`~torchrl_mbrl.runs.guard.RunDirectoryExistsError`.
        **overrides: :class:`PILCOConfig` fields (``num_basis=10``, ``opt_iters=5``, ...);
            an unknown name raises ``TypeError`` naming the closest one. ``controller`` also
            takes a controller module (``moment_match`` and ``forward`` over the augmented
            state); the config then records its class name, and :meth:`load` needs the
            module again (``PILCO.load(path, controller=MyController(...))``).

    A real step whose *raw* observation (before any angle conversion), action or reward is
    NaN/inf stops the run with a :class:`~torchrl_mbrl._common.nonfinite.NonFiniteError` naming the
    env
    id, the env step and the field (``on_nonfinite="raise"``), or ends the rollout at the last
    good state and counts it in the row's ``nonfinite_dropped`` (``"drop"``). A non-finite
    reset observation always raises.

    Examples:
        Tiny settings for a quick look (the presets are what learns):

        >>> agent = PILCO("Pendulum-v1", seed=0, num_basis=3, opt_iters=1, horizon=5,
        ...               gp_kwargs={"fit_iters": 5}, progress=False)
        >>> agent.config.num_basis, agent.config.squash  # overrides, then the preset/defaults
        (3, 'sin3')
        >>> agent.learn(1) is agent  # the random rollout (trial 0), then one PILCO trial
        True
        >>> [(r["trial"], r["env_steps"]) for r in agent.history]
        [(0, 40), (1, 80)]
        >>> {"return", "success", "predicted_cost", "realised_cost"} <= set(agent.history[-1])
        True
    """

    algo_name: ClassVar[str] = "pilco"
    checkpoint_name: ClassVar[str] = "agent.pt"
    budget_unit: ClassVar[str] = "trials"

    def __init__(
        self,
        env: str | gym.Env,
        config: PILCOConfig | None = None,
        *,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        out_dir: str | os.PathLike[str] | None = None,
        setup: PILCOSetup | None = None,
        overwrite: bool = False,
        **overrides: Any,
    ) -> None:
        env_id = env if isinstance(env, str) else (
            env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        )
        module = overrides.pop("controller", None)
        if isinstance(module, str):
            overrides["controller"], module = module, None
        elif module is not None and not isinstance(module, torch.nn.Module):
            raise ValueError(
                f"controller must be 'rbf', 'linear' or an nn.Module, got {module!r}."
            )
        base = PILCOConfig.for_env(env_id) if config is None else config
        if not isinstance(base, PILCOConfig):
            raise TypeError(f"config must be a PILCOConfig, got {type(base).__name__}.")
        if module is not None:
            overrides["controller"] = type(module).__qualname__
        self.config: PILCOConfig = base.replace(**overrides)
        cfg = self.config
        if module is None and cfg.controller not in ("rbf", "linear"):
            raise ValueError(
                f"controller must be 'rbf', 'linear' or an nn.Module, got {cfg.controller!r}"
                " (a config naming a custom controller class needs the module: pass "
                "controller=<module>)."
            )
        if cfg.num_random_rollouts < 1:
            raise ValueError("num_random_rollouts must be >= 1 (the GP needs data).")
        if cfg.trials < 0:
            raise ValueError(f"trials must be >= 0, got {cfg.trials}.")
        self.on_nonfinite: OnNonFinite = cfg.on_nonfinite
        self.env_id = env_id
        self.seed = seed
        self._seeds = spawn_seeds(seed, SEED_STREAMS)
        self.setup = setup if setup is not None else get_setup(env_id)
        # The first rollout seeds the first reset; the env's own stream continues from there.
        self.env = self.setup.make(None) if isinstance(env, str) else env
        self._env_seed_pending: int | None = self._seeds["env"]
        space = self.env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(
                f"PILCO needs a 1-d Box action space, got {space}; wrap the env (e.g. "
                "gymnasium.wrappers.RescaleAction) or pick a continuous-control env."
            )
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError("PILCO's squashed controllers need finite action bounds.")
        if self._seeds["action_space"] is not None:
            space.seed(self._seeds["action_space"])
        self.device = torch.device(device)
        self.horizon = int(cfg.horizon if cfg.horizon is not None else self.setup.episode_steps)
        self.state_dim = self.setup.state_dim
        self.angle_dims = tuple(self.setup.angle_dims)
        self.action_dim = int(space.shape[0])
        self.p_idx = augmented_input_indices(self.state_dim, self.angle_dims)
        self.ctrl_in = len(self.p_idx)
        self._rng = np.random.default_rng(self._seeds["random_actions"])
        self._restart_generator = torch.Generator()
        if self._seeds["restarts"] is None:
            self._restart_generator.seed()
        else:
            self._restart_generator.manual_seed(self._seeds["restarts"])
        self.cost = self.setup.cost.to(self.device)
        self.init_mean, self.init_cov = self.setup.init_gaussian(F64, self.device)
        self.controller = self._make_controller(
            module if module is not None else cfg.controller, cfg.num_basis, cfg.squash
        )
        self.gp = GPDynamics(
            max_inducing=cfg.max_inducing, device=self.device, seed=self._seeds["gp"],
            **cfg.gp_kwargs,
        )
        self.inputs: list[np.ndarray] = []  # per rollout [T, P + A]
        self.targets: list[np.ndarray] = []  # per rollout [T, D]
        self.trial = 0
        self.env_steps = 0
        self._clock(None)
        self.open_run_dir(out_dir, overwrite=overwrite)

    @property
    def budget_done(self) -> int:
        """PILCO trials run so far (the random rollouts of trial 0 not counted)."""
        return self.trial

    @property
    def succeeded(self) -> bool:
        """Whether a PILCO trial (not the random rollouts) has succeeded."""
        return any(r.get("success") is True and r.get("policy") == "pilco" for r in self.history)

    # ------------------------------------------------------------------ building blocks
    def _make_controller(
        self, controller: str | torch.nn.Module, num_basis: int, squash: str
    ) -> torch.nn.Module:
        low = torch.as_tensor(self.env.action_space.low, dtype=F64)
        high = torch.as_tensor(self.env.action_space.high, dtype=F64)
        if isinstance(controller, torch.nn.Module):
            return controller.to(self.device)
        if controller == "linear":
            return LinearController(
                self.ctrl_in, self.action_dim, action_low=low, action_high=high, squash=squash,
                seed=self._seeds["controller"], device=self.device,
            )
        if controller == "rbf":
            # Pseudo-inputs start around the start state's augmented distribution (as PILCO).
            mz, sz, _ = augment_angles(self.init_mean.cpu(), self.init_cov.cpu(), self.angle_dims)
            center = mz[self.p_idx]
            spread = torch.diagonal(sz)[self.p_idx].sqrt().clamp_min(0.05)
            return RBFController(
                self.ctrl_in, self.action_dim, num_basis, action_low=low, action_high=high,
                squash=squash, center=center, spread=spread, seed=self._seeds["controller"],
                device=self.device,
            )
        raise ValueError(f"controller must be 'rbf', 'linear' or an nn.Module, got {controller!r}.")

    def _augmented(self, states: np.ndarray) -> np.ndarray:
        """``[..., D]`` states -> ``[..., P]`` controller / GP inputs (angles as sin, cos)."""
        if not self.angle_dims:
            return states
        ang = states[..., list(self.angle_dims)]
        z = np.concatenate([states, np.sin(ang), np.cos(ang)], axis=-1)
        return z[..., self.p_idx]

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The controller's action for one observation (env units, float32)."""
        state = self.setup.state(obs)
        x = torch.as_tensor(self._augmented(state), dtype=F64, device=self.device)
        with torch.no_grad():
            u = self.controller(x[None])[0]
        return u.cpu().numpy().astype(self.env.action_space.dtype)

    # ------------------------------------------------------------------ real rollouts
    def rollout(self, random: bool = False) -> dict[str, Any]:
        """One episode of ``episode_steps`` control steps on the real env.

        Returns:
            dict with ``states`` ``[T + 1, D]``, ``actions`` ``[T, A]``, ``rewards`` ``[T]``,
            ``return``, ``success`` (bool or None), ``cost`` (summed cost of
            ``states[1:]``, PILCO's realised counterpart of the predicted ``J``) and
            ``nonfinite_dropped`` (0 or 1: the step that ended the rollout early).
        """
        space = self.env.action_space
        obs, info = self.env.reset(seed=self._env_seed_pending)  # seeds the first reset only
        self._env_seed_pending = None
        # The raw observation is checked: the state conversion (arctan2 of cos/sin) would
        # turn an inf into a finite, wrong angle.
        check_transition(env_id=self.env_id, step=self.env_steps, obs=obs)
        states, actions, rewards, infos = [self.setup.state(obs)], [], [], [info]
        dropped, taken = 0, 0  # taken: env.step calls, the run's step counter moves by them
        for _ in range(self.setup.episode_steps):
            step = self.env_steps + taken
            if random:
                action = self._rng.uniform(space.low, space.high).astype(space.dtype)
            else:
                action = self.act(obs)
            if not check_transition(env_id=self.env_id, step=step,
                                    on_nonfinite=self.on_nonfinite, action=action):
                dropped += 1
                break
            obs, reward, terminated, _, info = self.env.step(action)
            taken += 1
            if not check_transition(env_id=self.env_id, step=step,
                                    on_nonfinite=self.on_nonfinite, next_obs=obs, reward=reward):
                dropped += 1
                break  # the rollout ends at the last good state
            states.append(self.setup.state(obs))
            actions.append(np.asarray(action, dtype=np.float64))
            rewards.append(float(reward))
            infos.append(info)
            if terminated:
                break
        states_a = np.stack(states)
        if self.setup.success_fn is not None:
            success: bool | None = bool(self.setup.success_fn(states_a, infos))
        elif "is_success" in infos[-1]:
            success = bool(infos[-1]["is_success"])
        else:
            success = None
        z = self._full_augmented(states_a[1 : self.horizon + 1])
        cost = float(self.cost(torch.as_tensor(z, dtype=F64, device=self.device)).sum())
        self.env_steps += taken
        acts = np.stack(actions) if actions else np.zeros((0, self.action_dim))
        return {
            "states": states_a, "actions": acts, "rewards": np.asarray(rewards),
            "return": float(np.sum(rewards)), "success": success, "cost": cost,
            "nonfinite_dropped": dropped,
        }

    def _full_augmented(self, states: np.ndarray) -> np.ndarray:
        if not self.angle_dims:
            return states
        ang = states[..., list(self.angle_dims)]
        return np.concatenate([states, np.sin(ang), np.cos(ang)], axis=-1)

    def _transitions(self, ep: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        states, actions = ep["states"], ep["actions"]
        inputs = np.concatenate([self._augmented(states[:-1]), actions], axis=-1)
        deltas = states[1:] - states[:-1]
        if self.angle_dims:
            ad = list(self.angle_dims)
            deltas[:, ad] = _wrap_angle(deltas[:, ad])  # observations may wrap at +-pi
        return inputs, deltas

    def add_rollout(self, ep: dict[str, Any]) -> None:
        """Add an episode's transitions to the GP's data."""
        x, y = self._transitions(ep)
        self.inputs.append(x)
        self.targets.append(y)

    # ------------------------------------------------------------------ model and policy
    def fit_dynamics(self) -> dict[str, float]:
        """Fit the GP on all data; returns its fit-quality numbers."""
        x = torch.as_tensor(np.concatenate(self.inputs), dtype=F64, device=self.device)
        y = torch.as_tensor(np.concatenate(self.targets), dtype=F64, device=self.device)
        self.gp.fit(x, y)
        rep = self.gp.last_report
        ratio = [r / max(s, 1e-12) for r, s in zip(rep.train_rmse, rep.train_std, strict=True)]
        return {
            "gp_points": rep.num_points,
            "gp_sparse": rep.sparse,
            "gp_neg_mll": float(np.mean(rep.neg_mll)),
            "gp_train_rmse_ratio": float(np.mean(ratio)),
            "fit_seconds": rep.fit_seconds,
        }

    def predict_trajectory(
        self, horizon: int | None = None
    ) -> tuple[list[Tensor], list[Tensor], Tensor, Tensor]:
        """Propagate the start Gaussian through policy and GP for ``horizon`` steps.

        Returns:
            ``(means, covs, cost_mean [H], cost_var [H])``: the state Gaussians ``x_0..x_H``
            (lists of ``[D]`` and ``[D, D]``) and the expected cost (and its variance) of
            ``x_1..x_H``. Differentiable in the controller's parameters.
        """
        horizon = self.horizon if horizon is None else int(horizon)
        mean, cov = self.init_mean, self.init_cov
        means, covs, c_mean, c_var = [mean], [cov], [], []
        ctrl = self.controller
        cached = ctrl.cached_weights if isinstance(ctrl, CachesWeights) else contextlib.nullcontext
        aug = augment_angles(mean, cov, self.angle_dims)[:2]
        with cached():
            for _ in range(horizon):
                mean, cov, _ = propagate(mean, cov, self.controller, self.gp, self.angle_dims,
                                         augmented=aug)
                aug = augment_angles(mean, cov, self.angle_dims)[:2]
                cm, cv = self.cost.expected(*aug)
                means.append(mean)
                covs.append(cov)
                c_mean.append(cm)
                c_var.append(cv)
        return means, covs, torch.stack(c_mean), torch.stack(c_var)

    def expected_cost(self) -> Tensor:
        """``J``: the summed expected cost over the horizon (a differentiable scalar)."""
        return self.predict_trajectory()[2].sum()

    def _optimise_once(self) -> float:
        """One optimisation run; returns the lowest ``J`` it evaluated, with those parameters.

        L-BFGS's line search can step into parameters whose propagation fails numerically
        (a covariance that lost definiteness); the run then stops there and falls back to
        the best parameters it had evaluated.
        """
        params = [p for p in self.controller.parameters() if p.requires_grad]
        best: list[Any] = [math.inf, copy.deepcopy(self.controller.state_dict())]

        def track(loss: Tensor) -> None:
            value = float(loss.detach())
            if value < best[0]:
                best[0], best[1] = value, copy.deepcopy(self.controller.state_dict())

        try:
            self._run_optimizer(params, track)
        except (FloatingPointError, RuntimeError, NonFiniteError):  # LinAlgError: RuntimeError
            pass
        self.controller.load_state_dict(best[1])
        try:
            with torch.no_grad():
                value = float(self.expected_cost())
        except (RuntimeError, NonFiniteError):
            value = math.inf
        return min(value, best[0]) if math.isfinite(value) else value

    def _run_optimizer(self, params: list[Tensor], track: Any) -> None:
        def loss_and_grad(opt: torch.optim.Optimizer) -> Tensor:
            opt.zero_grad()
            loss = self.expected_cost()
            if not torch.isfinite(loss):
                raise FloatingPointError("PILCO's expected cost became NaN/inf")
            track(loss)
            loss.backward()
            return loss

        if self.config.optimizer == "lbfgs":
            lbfgs = torch.optim.LBFGS(
                params, lr=1.0, max_iter=self.config.opt_iters, line_search_fn="strong_wolfe",
                tolerance_grad=1e-7, tolerance_change=1e-9, history_size=50,
            )
            lbfgs.step(lambda: loss_and_grad(lbfgs))
        else:
            adam = torch.optim.Adam(params, lr=self.config.lr)
            for _ in range(self.config.opt_iters):
                loss_and_grad(adam)
                adam.step()

    def optimise_policy(self) -> dict[str, float]:
        """Minimise ``J`` over the controller's parameters (with optional restarts)."""
        start = time.perf_counter()
        best_state = copy.deepcopy(self.controller.state_dict())
        try:
            with torch.no_grad():
                best = float(self.expected_cost())
        except (RuntimeError, NonFiniteError):  # the previous policy fails under the new GP
            best = math.inf
        initial = best
        gen = self._restart_generator
        for attempt in range(1 + self.config.opt_restarts):
            if attempt > 0:  # restart from the best parameters, perturbed
                self.controller.load_state_dict(best_state)
                with torch.no_grad():
                    for p in self.controller.parameters():
                        noise = torch.randn(p.shape, generator=gen, dtype=p.dtype)
                        p.add_(0.1 * noise.to(p.device) * (p.abs().mean() + 1e-3))
            value = self._optimise_once()
            if value < best:
                best, best_state = value, copy.deepcopy(self.controller.state_dict())
        self.controller.load_state_dict(best_state)
        if not math.isfinite(best):
            raise FloatingPointError(
                "PILCO's policy search found no parameters with a finite expected cost: the "
                "moment propagation fails numerically. Raise the GP's noise_floor "
                "(gp_kwargs={'noise_floor': 1e-4}) or shorten the horizon."
            )
        return {"initial_cost": initial, "opt_seconds": time.perf_counter() - start}

    def _gp_test(self, x: np.ndarray, y: np.ndarray) -> dict[str, float]:
        """One-step accuracy of the current GP on new transitions (before they are added)."""
        xt = torch.as_tensor(x, dtype=F64, device=self.device)
        yt = torch.as_tensor(y, dtype=F64, device=self.device)
        with torch.no_grad():
            mean, var = self.gp.predict(xt, include_noise=True)
        std = yt.std(0).clamp_min(1e-12)
        rmse = (mean - yt).pow(2).mean(0).sqrt()
        nll = 0.5 * ((mean - yt) ** 2 / var + var.log() + math.log(2 * math.pi)).mean()
        return {"gp_test_rmse_ratio": float((rmse / std).mean()), "gp_test_nll": float(nll)}

    @torch.no_grad()
    def trial_lenses(
        self,
        ep: dict[str, Any],
        predicted_means: Sequence[Tensor],
        predicted_cost: float,
    ) -> dict[str, float]:
        """The three lenses' keys of a trial, computed before its rollout joins the data.

        PILCO's pieces of the one lens orchestration
        (:func:`~torchrl_mbrl.diagnostics.lenses.lens_row`):

        - fidelity/uncertainty on the rollout's transitions (the fresh data) under the GP
          that planned the trial: predictive mean and variance (latent + noise) of the state
          increments, in units of the training targets' std; the error ranks against the
          latent (epistemic) GP variance;
        - ``fidelity/open_loop_rmse_h{h}``: the moment-matched predicted state mean
          ``h`` steps ahead (from the start distribution, under the policy) vs the executed
          state at step ``h``, angles wrapped, env units;
        - decision: ``-predicted_cost`` vs ``-realised_cost`` as returns (gap =
          ``realised_cost - predicted_cost``); the share of the predicted trajectory's GP
          inputs (mean state, the controller's action there) whose latent variance exceeds
          the 95th percentile of it at the GP's training inputs.

        No ``fidelity/holdout_*``: the GP fits on all the data.

        Args:
            ep (dict): the trial's :meth:`rollout`.
            predicted_means (sequence of Tensor): the predicted state means ``x_0..x_H``
                (``[D]`` each, :meth:`predict_trajectory`).
            predicted_cost (float): ``J`` of the trial.
        """
        x, y = self._transitions(ep)
        y_train = torch.as_tensor(np.concatenate(self.targets), dtype=F64, device=self.device)
        scale = y_train.std(0).clamp_min(1e-12)  # the GP's training target std (train_std)
        fresh = None
        if x.shape[0] > 0:
            xt = torch.as_tensor(x, dtype=F64, device=self.device)
            yt = torch.as_tensor(y, dtype=F64, device=self.device)
            mean, latent = self.gp.predict(xt)
            fresh = FreshPrediction(mean=mean, var=latent + self.gp.noise_var[None, :],
                                    target=yt, epistemic_var=latent, scale=scale)
        open_loop = path_open_loop_metrics(predicted_means, ep["states"],
                                           angle_dims=self.angle_dims)
        states = torch.stack(list(predicted_means[:-1])).cpu().numpy()  # x_0 .. x_{H-1}
        z = torch.as_tensor(self._augmented(states), dtype=F64, device=self.device)
        query = torch.cat([z, self.controller(z)], dim=-1)
        train_x = torch.as_tensor(np.concatenate(self.inputs), dtype=F64, device=self.device)
        decision = DecisionEvidence(
            -predicted_cost, -ep["cost"],
            query_spread=spread_score(self.gp.predict(query)[1], scale),
            reference_spread=spread_score(self.gp.predict(train_x)[1], scale),
        )
        return lens_row(fresh, open_loop=open_loop, decision=decision)

    # ------------------------------------------------------------------ main loop
    def _log(self, row: dict[str, Any]) -> None:
        row["wall_time_s"] = round(time.perf_counter() - self._wall0, 3)
        row["cpu_time_s"] = round(time.process_time() - self._cpu0, 3)
        self._log_row(row, band=("predicted_cost_low", "predicted_cost_high"),
                      extra=("realised_cost", "predicted_cost"))
        self.write_checkpoint()

    def learn(self, num_trials: int | None = None, *, stop_on_success: bool | None = None) -> PILCO:
        """Random rollout(s) (first call only: trial 0), then ``num_trials`` PILCO trials.

        Each row (:attr:`history`) is checkpointed with the run directory (``agent.pt``,
        ``summary.json``) as soon as it is logged.

        Args:
            num_trials (int, optional): policy-search trials (each: fit the GP, optimise
                the policy, one rollout); default ``config.trials``.

        Keyword Args:
            stop_on_success (bool, optional): stop after the first successful trial
                (default ``config.stop_on_success``); once a trial succeeded, a further
                ``learn`` with it runs nothing (a resumed, finished run stays finished).

        Returns:
            PILCO: ``self``. The rows (trial 0 = the random rollouts) have ``trial``,
            ``env_steps``, ``return``, ``success``, ``predicted_cost`` (``J`` before the
            rollout) with ``predicted_cost_low/high`` (``J`` -/+ the summed per-step cost
            std), ``realised_cost``, GP fit numbers (``gp_neg_mll``, ``gp_train_rmse_ratio``,
            ``gp_test_rmse_ratio`` and ``gp_test_nll`` on the trial's new data),
            ``fit_seconds``, ``opt_seconds``, ``wall_time_s`` and ``cpu_time_s``; the PILCO
            trials also carry the three lenses' keys (:meth:`trial_lenses`,
            :mod:`torchrl_mbrl.diagnostics.lenses`), all but ``fidelity/holdout_*``.
        """
        n = self.config.trials if num_trials is None else int(num_trials)
        stop = self.config.stop_on_success if stop_on_success is None else bool(stop_on_success)
        if not self.inputs:
            dropped = 0
            for _ in range(self.config.num_random_rollouts):
                ep = self.rollout(random=True)
                dropped += ep["nonfinite_dropped"]
                self.add_rollout(ep)
            row0 = {
                "trial": 0, "env_steps": self.env_steps, "return": ep["return"],
                "success": ep["success"], "realised_cost": ep["cost"], "policy": "random",
            }
            if self.on_nonfinite == "drop":
                row0["nonfinite_dropped"] = dropped
            self._log(row0)
        if stop and self.succeeded:
            return self
        bar = (self.logger.progress if self.logger is not None else _tqdm)(
            range(n), total=n, desc=f"PILCO {self.env_id}", disable=not self.config.progress,
        )
        for _ in bar:
            if self.logger is not None:
                self.logger.check()  # a dead run dir stops the run here, not at the end
            self.trial += 1
            fit = self.fit_dynamics()
            opt = self.optimise_policy()
            with torch.no_grad():
                means, covs, c_mean, c_var = self.predict_trajectory()
            predicted = float(c_mean.sum())
            spread = float(c_var.sqrt().sum())
            ep = self.rollout()
            x, y = self._transitions(ep)
            test = self._gp_test(x, y)
            lenses = self.trial_lenses(ep, means, predicted)
            self.add_rollout(ep)
            with torch.no_grad():
                state = torch.as_tensor(self._augmented(ep["states"][:-1]), dtype=F64,
                                        device=self.device)
                action_std = float(self.controller(state).std(0).mean())
            row = {
                "trial": self.trial, "env_steps": self.env_steps, "return": ep["return"],
                "success": ep["success"], "predicted_cost": predicted,
                "predicted_cost_low": predicted - spread, "predicted_cost_high": predicted + spread,
                "realised_cost": ep["cost"], "final_state_std": float(
                    torch.diagonal(covs[-1]).sqrt().mean()),
                "action_std": action_std, **fit, **opt, **test, "policy": "pilco", **lenses,
            }
            if self.on_nonfinite == "drop":
                row["nonfinite_dropped"] = ep["nonfinite_dropped"]
            self._log(row)
            bar.set_postfix(ret=f"{ep['return']:.2f}", J=f"{predicted:.2f}", ok=ep["success"])
            if stop and ep["success"]:
                break
        return self

    def summary(self) -> dict[str, Any]:
        """``summary.json``: the shared headline numbers plus the first successful trial."""
        first = next((r["trial"] for r in self.history
                      if r.get("success") is True and r.get("policy") == "pilco"), None)
        return {**super().summary(), "first_success_trial": first,
                "setup_notes": self.setup.notes}


def _tqdm(iterable: Sequence[int], **kwargs: Any) -> tqdm:
    from tqdm.auto import tqdm as auto_tqdm

    return auto_tqdm(iterable, dynamic_ncols=True, **kwargs)
