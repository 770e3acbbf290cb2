"""MBPO's epochs: one history row per epoch, its evaluation episodes, and exact checkpoints."""

from __future__ import annotations

import pathlib
import time
from typing import Any, TypeVar

import numpy as np

from sb3_mbrl.mbpo.envs import make_env_for
from torchrl_mbrl._common.serialization import check_writable

__all__ = ["EpochLogMixin"]

SelfMBPO = TypeVar("SelfMBPO", bound="EpochLogMixin")


class EpochLogMixin:
    """
    The run of :class:`~sb3_mbrl.MBPO`: :meth:`learn`, and between SB3's iterations, at an
    epoch's end its row (:meth:`evaluate` and the training episodes) and a checkpoint, then an
    exact checkpoint at the next episode start.
    """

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
        epochs = self.num_timesteps // self.config.epoch_length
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

    def _save_checkpoint(self, path: pathlib.Path) -> pathlib.Path:
        # the run directory's checkpoint (RunDirMixin.write_checkpoint): the agent with its
        # resume state, holding the time spent so far
        if self._session_start is not None:
            self._time_spent = self._elapsed()
            self._session_start = (time.perf_counter(), time.process_time())
        self.save(path, resume_state=True)
        return path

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
            if self.config.on_nonfinite == "drop":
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
            env = self._eval_env = make_env_for(
                self._made_env_id, self.policy_class, self._made_env_observation
            )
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
