"""The PILCO trainer: GP dynamics, analytic policy evaluation and gradient-based policy search.

Per trial (Deisenroth & Rasmussen, 2011):

1. fit the GP (:class:`~torchrl_mbrl.pilco.GPDynamics`) on all transitions so far, inputs
   ``[state (angles as sin/cos), action]``, targets the state increments;
2. improve the policy: minimise the summed expected cost ``J = sum_t E[c(x_t)]`` of the
   Gaussian state distribution propagated through controller and GP by moment matching
   (:func:`~torchrl_mbrl.pilco.propagate`), by its autograd gradient (L-BFGS or Adam);
3. run the policy on the real env once and add its transitions to the data.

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
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from torchrl_mbrl.checks import NonFiniteError, OnNonFinite, check_transition
from torchrl_mbrl.experiment import RunLogger
from torchrl_mbrl.io import load_checkpoint, save_checkpoint
from torchrl_mbrl.pilco.controllers import LinearController, RBFController
from torchrl_mbrl.pilco.gp import GPDynamics
from torchrl_mbrl.pilco.propagation import augment_angles, augmented_input_indices, propagate
from torchrl_mbrl.pilco.setups import PILCOSetup, get_setup

__all__ = ["PILCO"]

F64 = torch.float64


def _wrap_angle(x: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(x), np.cos(x))


def _plain(value: Any) -> Any:
    # numpy scalars -> Python numbers, arrays -> tensors: what weights_only loading accepts.
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    return value


class PILCO:
    """PILCO: probabilistic inference for learning control, as a standalone trainer.

    Args:
        env (str or gym.Env): an env id with a PILCO setup (``mbrl/CartPoleSwingUp-v0``,
            ``Pendulum-v1``; see :func:`~torchrl_mbrl.pilco.setups.get_setup`) or an env
            together with ``setup=``.

    Keyword Args:
        seed (int, optional): seeds the env, the random rollouts, the controller's initial
            parameters and the GP's subset draws; the same seed gives the same run on CPU.
        setup (PILCOSetup, optional): overrides the built-in setup of the id.
        controller (str or nn.Module): ``"rbf"`` (default, :class:`RBFController`),
            ``"linear"`` (:class:`LinearController`) or a controller instance with
            ``moment_match`` and ``forward`` over the augmented state.
        num_basis (int): RBF basis functions (default 50).
        squash (str): ``"sin3"`` (default, PILCO's), ``"sin"`` or ``"none"``.
        horizon (int, optional): planning horizon in steps (default: the setup's episode length).
        num_random_rollouts (int): rollouts with uniform random actions before the first
            trial (default 1).
        optimizer (str): ``"lbfgs"`` (default) or ``"adam"``.
        opt_iters (int): L-BFGS iterations or Adam steps per trial (default 100).
        opt_restarts (int): extra optimisations from perturbed parameters per trial; the
            best of all is kept (default 0).
        lr (float): Adam's learning rate (default 0.01; L-BFGS uses a line search).
        max_inducing (int, optional): the GP goes sparse (FITC) above this many points
            (default 300).
        gp_kwargs (dict, optional): more keyword arguments of :class:`GPDynamics`.
        device (str or torch.device): where the GP, controller and cost live (default CPU).
        out_dir (str or Path, optional): run directory (``config.json``, ``progress.csv`` /
            ``.json``, ``learning_curve.png``, ``pilco.pt`` saved after every trial); nothing
            is written without it. Every file is written atomically, and the directory's
            writability is checked before every trial.
        progress (bool): show a progress bar (default True).
        on_nonfinite (str): what to do with a real step whose *raw* observation (before any
            angle conversion), action or reward is NaN/inf: ``"raise"`` (default) stops with a
            :class:`~torchrl_mbrl.checks.NonFiniteError` naming the env id, the env step
            (counted from 0 over the run) and the field; ``"drop"`` ends the rollout at the
            last good state (the bad step is not stored) and counts it in the row's
            ``nonfinite_dropped``. A non-finite reset observation always raises.

    Examples:
        >>> agent = PILCO("mbrl/CartPoleSwingUp-v0", seed=0, num_basis=10, opt_iters=2,
        ...               progress=False)
        >>> rows = agent.learn(1)  # the random rollout (trial 0), then one PILCO trial
        >>> [(r["trial"], r["env_steps"]) for r in rows]
        [(0, 40), (1, 80)]
        >>> {"return", "success", "predicted_cost", "realised_cost"} <= set(rows[-1])
        True
    """

    def __init__(
        self,
        env: str | gym.Env,
        *,
        seed: int | None = None,
        setup: PILCOSetup | None = None,
        controller: str | torch.nn.Module = "rbf",
        num_basis: int = 50,
        squash: str = "sin3",
        horizon: int | None = None,
        num_random_rollouts: int = 1,
        optimizer: str = "lbfgs",
        opt_iters: int = 100,
        opt_restarts: int = 0,
        lr: float = 0.01,
        max_inducing: int | None = 300,
        gp_kwargs: dict[str, Any] | None = None,
        device: str | torch.device = "cpu",
        out_dir: str | os.PathLike[str] | None = None,
        progress: bool = True,
        on_nonfinite: OnNonFinite = "raise",
    ) -> None:
        if on_nonfinite not in ("raise", "drop"):
            raise ValueError(f"on_nonfinite must be 'raise' or 'drop', got {on_nonfinite!r}.")
        self.on_nonfinite: OnNonFinite = on_nonfinite
        if isinstance(env, str):
            env_id = env
            self.setup = setup if setup is not None else get_setup(env_id)
            self.env = self.setup.make(seed)
        else:
            env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
            self.setup = setup if setup is not None else get_setup(env_id)
            self.env = env
            if seed is not None:
                self.env.reset(seed=seed)  # seed the first reset here, then continue the stream
                self.env.action_space.seed(seed)
        if optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {optimizer!r}.")
        if num_random_rollouts < 1:
            raise ValueError("num_random_rollouts must be >= 1 (the GP needs data).")
        space = self.env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(
                f"PILCO needs a 1-d Box action space, got {space}; wrap the env (e.g. "
                "gymnasium.wrappers.RescaleAction) or pick a continuous-control env."
            )
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError("PILCO's squashed controllers need finite action bounds.")
        self.env_id = env_id
        self.seed = seed
        self.device = torch.device(device)
        self.horizon = int(horizon if horizon is not None else self.setup.episode_steps)
        self.num_random_rollouts = int(num_random_rollouts)
        self.optimizer, self.opt_iters = optimizer, int(opt_iters)
        self.opt_restarts, self.lr = int(opt_restarts), float(lr)
        self.progress = bool(progress)
        self.state_dim = self.setup.state_dim
        self.angle_dims = tuple(self.setup.angle_dims)
        self.action_dim = int(space.shape[0])
        self.p_idx = augmented_input_indices(self.state_dim, self.angle_dims)
        self.ctrl_in = len(self.p_idx)
        self._rng = np.random.default_rng(seed)
        self.cost = self.setup.cost.to(self.device)
        self.init_mean, self.init_cov = self.setup.init_gaussian(F64, self.device)
        self.config: dict[str, Any] = {
            "algo": "pilco", "env_id": env_id, "seed": seed, "controller": str(controller),
            "num_basis": num_basis, "squash": squash, "horizon": self.horizon,
            "num_random_rollouts": num_random_rollouts, "optimizer": optimizer,
            "opt_iters": opt_iters, "opt_restarts": opt_restarts, "lr": lr,
            "max_inducing": max_inducing, "gp_kwargs": gp_kwargs or {}, "device": str(device),
            "on_nonfinite": on_nonfinite, "setup_notes": self.setup.notes,
        }
        self.controller = self._make_controller(controller, num_basis, squash)
        self.gp = GPDynamics(
            max_inducing=max_inducing, device=self.device, seed=seed, **(gp_kwargs or {})
        )
        self.inputs: list[np.ndarray] = []  # per rollout [T, P + A]
        self.targets: list[np.ndarray] = []  # per rollout [T, D]
        self.rows: list[dict[str, Any]] = []
        self.trial = 0
        self.env_steps = 0
        self.logger = (
            RunLogger(out_dir, config=self.config, x_key="trial", y_key="return",
                      title=f"PILCO on {env_id}")
            if out_dir is not None else None
        )
        self._start = time.perf_counter()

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
                seed=self.seed, device=self.device,
            )
        if controller == "rbf":
            # Pseudo-inputs start around the start state's augmented distribution (as PILCO).
            mz, sz, _ = augment_angles(self.init_mean.cpu(), self.init_cov.cpu(), self.angle_dims)
            center = mz[self.p_idx]
            spread = torch.diagonal(sz)[self.p_idx].sqrt().clamp_min(0.05)
            return RBFController(
                self.ctrl_in, self.action_dim, num_basis, action_low=low, action_high=high,
                squash=squash, center=center, spread=spread, seed=self.seed, device=self.device,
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
        obs, info = self.env.reset()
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
        cached = getattr(self.controller, "cached_weights", contextlib.nullcontext)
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

        if self.optimizer == "lbfgs":
            lbfgs = torch.optim.LBFGS(
                params, lr=1.0, max_iter=self.opt_iters, line_search_fn="strong_wolfe",
                tolerance_grad=1e-7, tolerance_change=1e-9, history_size=50,
            )
            lbfgs.step(lambda: loss_and_grad(lbfgs))
        else:
            adam = torch.optim.Adam(params, lr=self.lr)
            for _ in range(self.opt_iters):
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
        gen = torch.Generator().manual_seed(
            (0 if self.seed is None else int(self.seed)) * 1000 + self.trial
        )
        for attempt in range(1 + self.opt_restarts):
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

    # ------------------------------------------------------------------ main loop
    def _log(self, row: dict[str, Any]) -> None:
        row.setdefault("wall_time_s", round(time.perf_counter() - self._start, 3))
        self.rows.append(row)
        if self.logger is not None:
            self.logger.log(row)
            self.logger.plot(band=("predicted_cost_low", "predicted_cost_high"),
                             extra=("realised_cost", "predicted_cost"))

    def learn(self, num_trials: int, *, stop_on_success: bool = False) -> list[dict[str, Any]]:
        """Random rollout(s) (first call only), then ``num_trials`` PILCO trials.

        Args:
            num_trials (int): policy-search trials (each: fit GP, optimise policy, one rollout).
            stop_on_success (bool): stop after the first successful trial.

        Returns:
            list of dict: one row per trial (trial 0 = the random rollouts) with ``trial``,
            ``env_steps``, ``return``, ``success``, ``predicted_cost`` (``J`` before the
            rollout) with ``predicted_cost_low/high`` (``J`` -/+ the summed per-step cost
            std), ``realised_cost``, GP fit numbers (``gp_neg_mll``, ``gp_train_rmse_ratio``,
            ``gp_test_rmse_ratio`` and ``gp_test_nll`` on the trial's new data), ``fit_seconds``,
            ``opt_seconds`` and ``wall_time_s``.
        """
        if not self.inputs:
            dropped = 0
            for _ in range(self.num_random_rollouts):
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
            if self.logger is not None:
                self.save(self.logger.out_dir / "pilco.pt")
        bar = (self.logger.progress if self.logger is not None else _tqdm)(
            range(num_trials), total=num_trials, desc=f"PILCO {self.env_id}",
            disable=not self.progress,
        )
        for _ in bar:
            if self.logger is not None:
                self.logger.check()  # a dead run dir stops the run here, not at the end
            self.trial += 1
            fit = self.fit_dynamics()
            opt = self.optimise_policy()
            with torch.no_grad():
                _, covs, c_mean, c_var = self.predict_trajectory()
                action_std = None
            predicted = float(c_mean.sum())
            spread = float(c_var.sqrt().sum())
            ep = self.rollout()
            x, y = self._transitions(ep)
            test = self._gp_test(x, y)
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
                "action_std": action_std, **fit, **opt, **test, "policy": "pilco",
            }
            if self.on_nonfinite == "drop":
                row["nonfinite_dropped"] = ep["nonfinite_dropped"]
            self._log(row)
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(ret=f"{ep['return']:.2f}", J=f"{predicted:.2f}",
                                ok=ep["success"])
            if self.logger is not None:
                self.save(self.logger.out_dir / "pilco.pt")
            if stop_on_success and ep["success"]:
                break
        return self.rows

    # ------------------------------------------------------------------ save / load
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save the GP's data and hyperparameters, the controller and the rows to ``path``.

        Arrays are stored as tensors and the rest as plain containers, written atomically
        with :func:`torchrl_mbrl.io.save_checkpoint`, so :meth:`load` reads the file with
        ``torch.load(..., weights_only=True)`` and a failing write keeps the previous file.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {
            "config": _plain(self.config),
            "controller_class": type(self.controller).__name__,
            "controller": self.controller.state_dict(),
            "gp": self.gp.get_state() if self.gp.is_fitted else None,
            "inputs": _plain(self.inputs), "targets": _plain(self.targets),
            "rows": _plain(self.rows), "trial": self.trial, "env_steps": self.env_steps,
        }
        return save_checkpoint(state, path, kind="pilco")

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], env: str | gym.Env | None = None, **kwargs: Any
    ) -> PILCO:
        """Rebuild a trainer from :meth:`save` (``env`` defaults to the saved env id).

        ``kwargs`` override the saved constructor arguments (e.g. ``out_dir``, ``device``).
        The file is read with ``torch.load(..., weights_only=True)``: it cannot run code.

        Raises:
            CheckpointError: a truncated/corrupt file, one that would need unpickling
                arbitrary objects (files from before 0.1.0 held numpy arrays: re-create them),
                another algorithm's file (the message names its loader), or one that lacks
                what this version needs.
        """
        state = load_checkpoint(
            path, kind="pilco", loader="PILCO.load",
            required=("config", "controller", "gp", "inputs", "targets"),
        )
        cfg = dict(state["config"])
        env = cfg["env_id"] if env is None else env
        ctrl = cfg["controller"] if cfg["controller"] in ("rbf", "linear") else "rbf"
        args = {
            "seed": cfg["seed"], "controller": ctrl, "num_basis": cfg["num_basis"],
            "squash": cfg["squash"], "horizon": cfg["horizon"],
            "num_random_rollouts": cfg["num_random_rollouts"], "optimizer": cfg["optimizer"],
            "opt_iters": cfg["opt_iters"], "opt_restarts": cfg["opt_restarts"], "lr": cfg["lr"],
            "max_inducing": cfg["max_inducing"], "gp_kwargs": cfg["gp_kwargs"],
            "device": cfg["device"], "on_nonfinite": cfg.get("on_nonfinite", "raise"),
        }
        args.update(kwargs)
        agent = cls(env, **args)
        agent.controller.load_state_dict(state["controller"])
        if state["gp"] is not None:
            agent.gp.load_state({k: (None if v is None else v.to(agent.device))
                                 for k, v in state["gp"].items()})
        agent.inputs = [np.asarray(t.numpy()) for t in state["inputs"]]
        agent.targets = [np.asarray(t.numpy()) for t in state["targets"]]
        agent.rows, agent.trial = [dict(r) for r in state["rows"]], int(state["trial"])
        agent.env_steps = int(state["env_steps"])
        return agent


def _tqdm(iterable: Sequence[int], **kwargs: Any):
    from tqdm.auto import tqdm

    return tqdm(iterable, dynamic_ncols=True, **kwargs)
