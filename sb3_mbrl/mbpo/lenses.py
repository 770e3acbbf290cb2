"""MBPO's lenses: the model's fidelity, uncertainty and decision quality on fresh real data."""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th

from sb3_mbrl.buffers import real_indices
from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.diagnostics.lenses import LENS_KEYS, DecisionEvidence, lens_row
from torchrl_mbrl.diagnostics.probes import (
    LensModel,
    fresh_prediction,
    model_spread,
    pooled_open_loop_metrics,
)
from torchrl_mbrl.models.branches import take_rows

__all__ = ["LensMixin"]

_LOG = logging.getLogger(__name__)


class LensMixin:
    """
    The model diagnostics of :class:`~sb3_mbrl.MBPO`: the three lenses of each refit
    (:meth:`lens_metrics`), the one-step calibration on the transitions collected since the
    last fit and the fit report, logged under the lens keys and ``model/`` (every ``model/``
    value, the branches' and timings' too, goes through ``_record`` into :attr:`model_stats`).
    """

    def _record(self, key: str, value: float) -> None:
        # a model/* value: logged, and kept after the logger dumps (the history rows copy it)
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
        num_t = len(real_indices(rb, steps))
        ends = rb.dones[real_indices(rb, steps)].reshape(num_t, n_envs) > 0.5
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
        real env steps (:mod:`torchrl_mbrl.diagnostics.lenses`' keys, assembled by its one
        orchestration, :func:`~torchrl_mbrl.diagnostics.lenses.lens_row`; ``learn`` calls it
        before each refit with the steps since the last fit, which the model has not seen).
        A model that is no :class:`~torchrl_mbrl.diagnostics.probes.LensModel` (a custom
        ``dynamics_model_class`` with only the fit/sample contract) gets no lens keys.

        - ``fidelity/fresh_*``, ``uncertainty/*``: one-step predictions of those transitions
          (:func:`~torchrl_mbrl.diagnostics.probes.fresh_prediction`, standardised target
          units);
        - ``fidelity/open_loop_rmse_h{h}``: the model rolled open-loop under the executed
          actions along the executed trajectory (env units), from start states of every
          contiguous piece of it (episode ends break it; per env), the pieces' RMSEs pooled
          per horizon weighted by their windows
          (:func:`~torchrl_mbrl.diagnostics.probes.pooled_open_loop_metrics`);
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
        if not isinstance(model, LensModel):
            # a custom dynamics_model_class with only the fit/sample contract
            _LOG.warning("MBPO lenses: %s has no predict/target_std: no lens keys logged.",
                         type(model).__name__)
            return {}
        to = dict(device=self.device, dtype=th.float32)
        (obs, act, nxt, rew, _), segments = self._fresh_segments(steps)
        state, next_state = layout.state(obs).to(**to), layout.state(nxt).to(**to)
        action = self._unscale_action(th.as_tensor(act, **to))
        fresh = fresh_prediction(model, state, action, next_state)
        # fidelity: open-loop along each contiguous piece, pooled per horizon
        open_loop = pooled_open_loop_metrics(
            model,
            ((th.cat([state[rows], next_state[rows[-1:]]]), action[rows]) for rows, _ in segments),
            generator=gen,
        )

        # decision: model branches vs the real continuation from the same start states
        horizon = self.config.lens_horizon
        starts, realised = [], []
        for rows, terminated in segments:
            for i in range(len(rows)):
                if i + horizon <= len(rows) or terminated:
                    starts.append(rows[i])
                    realised.append(float(rew[rows[i : i + horizon]].sum()))
        if not starts:
            return lens_row(fresh, open_loop=open_loop)
        pick = np.unique(np.linspace(0, len(starts) - 1, min(max_starts, len(starts))).round())
        pick = pick.astype(int)
        start_rows = np.asarray(starts)[pick]
        realised_return = float(np.mean(np.asarray(realised)[pick]))
        branch = self._to_torch(take_rows(obs, np.repeat(start_rows, num_particles)))
        ret = th.zeros(len(start_rows) * num_particles, device=self.device)
        queries: list[tuple[th.Tensor, th.Tensor]] = []
        devices = [self.device] if self.device.type == "cuda" else []
        self.policy.set_training_mode(False)
        with th.random.fork_rng(devices=devices):  # the policy's draws, from the lens stream
            policy_seed = int(th.randint(2**62, (1,), generator=gen, device=gen.device))
            th.default_generator.manual_seed(policy_seed)
            if devices:
                index = th.cuda.current_device() if self.device.index is None else self.device.index
                th.cuda.default_generators[index].manual_seed(policy_seed)
            # every particle stays in place (row i is start i // num_particles) until it ends
            for rows in self._branches(branch, horizon, gen, drop_ended=False):
                alive, step = rows.alive, rows.step
                assert alive is not None
                queries.append((step.state[alive], step.env_action[alive]))
                ret += th.where(alive, step.reward, th.zeros_like(step.reward))
        predicted_return = float(ret.reshape(len(start_rows), num_particles).mean())
        query_spread = reference_spread = None  # no off-support key without them
        reference = self._lens_reference_rows(steps)
        if reference is not None and queries:
            try:
                query_spread = model_spread(
                    model, th.cat([q[0] for q in queries]), th.cat([q[1] for q in queries])
                )
                reference_spread = model_spread(model, *reference)
            except NonFiniteError:
                query_spread = reference_spread = None
        decision = DecisionEvidence(predicted_return, realised_return,
                                    query_spread=query_spread, reference_spread=reference_spread)
        return lens_row(fresh, open_loop=open_loop, decision=decision)

    def _lens_reference_rows(
        self, fresh_steps: int, max_rows: int = 4096
    ) -> tuple[th.Tensor, th.Tensor] | None:
        """Up to ``max_rows`` evenly spaced real ``(state, action)`` rows (env units) other
        than the newest ``fresh_steps`` env steps: what the current model was fitted on."""
        rb = self.replay_buffer
        assert rb is not None
        idx = real_indices(rb)
        keep = ~np.isin(idx, real_indices(rb, fresh_steps))
        if not keep.any():
            return None
        obs, act, *_ = self.real_transitions()
        rows = np.flatnonzero(np.repeat(keep, rb.n_envs))
        rows = rows[np.unique(np.linspace(0, len(rows) - 1, min(max_rows, len(rows))).round())
                    .astype(int)]
        to = dict(device=self.device, dtype=th.float32)
        state = self._layout.state(take_rows(obs, rows)).to(**to)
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
