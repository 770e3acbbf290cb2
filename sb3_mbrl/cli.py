"""``mbrl train mbpo``: an MBPO (or SAC baseline) run with the shared run-directory outputs.

The run directory holds what every ``mbrl train`` run writes (``config.json``,
``progress.csv``/``progress.json`` with one row per evaluation: ``env_steps``, ``return``,
``return_std``, ...; ``learning_curve.png``) plus SB3's own logs (``sb3/progress.csv`` and
stdout), the agent (``model.zip``, saved at every evaluation, so a crashed run keeps its last
checkpoint) and ``summary.json`` at the end. The agent and the summary are written atomically
(temp file + rename: a failing write leaves the previous copy), and every evaluation first
checks that the run directory is still writable, so a dead directory stops the run there and
not after all the training.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

from sb3_mbrl.mbpo import MBPO
from torchrl_mbrl.io import atomic_write, check_writable

__all__ = ["EvalRowsCallback", "build_parser", "cli_main", "save_agent"]


def save_agent(agent: BaseAlgorithm, path: str | os.PathLike[str]) -> Path:
    """
    Save an SB3 agent (MBPO or SAC) to ``path`` atomically.

    The zip is built in memory, then written to a temp file beside ``path`` and renamed, so a
    failing write leaves the previous file loadable.

    :param agent: The agent
    :param path: The zip file
    :return: ``path``
    """
    buf = io.BytesIO()
    agent.save(buf)
    return atomic_write(path, buf.getvalue())


class EvalRowsCallback(BaseCallback):
    """
    Every ``eval_freq`` env steps (and at the start and end), evaluate the agent for
    ``n_eval_episodes`` deterministic episodes and log a row to a ``RunLogger``.

    Rows: ``env_steps``, ``return`` (mean), ``return_std``, ``return_min``, ``return_max``,
    ``train_time_s`` (wall-clock spent in ``learn`` outside evaluations), the latest
    ``model/*`` values MBPO logged (prefixed ``model_``) and, with ``on_nonfinite="drop"``,
    ``nonfinite_dropped``.

    With ``checkpoint_path``, each evaluation first checks that its directory is writable
    (raising ``OSError`` at once when it is not) and, after the row, saves the agent there
    atomically.

    :param eval_env: Env to evaluate on (separate from the training env)
    :param run_logger: A :class:`torchrl_mbrl.experiment.RunLogger`
    :param eval_freq: Env steps between evaluations
    :param n_eval_episodes: Episodes per evaluation
    :param plot: Redraw the learning curve after each row
    :param checkpoint_path: Save the agent here at every evaluation (default: no checkpoint)
    """

    def __init__(
        self,
        eval_env: Any,
        run_logger: Any,
        eval_freq: int,
        n_eval_episodes: int = 5,
        plot: bool = True,
        verbose: int = 0,
        checkpoint_path: str | os.PathLike[str] | None = None,
    ) -> None:
        super().__init__(verbose)
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.eval_env = eval_env
        self.run_logger = run_logger
        self.eval_freq = int(eval_freq)
        self.n_eval_episodes = int(n_eval_episodes)
        self.plot = plot
        self.train_time_s = 0.0
        self._next_eval = 0
        self._t0 = 0.0
        self._last_steps = -1

    def _on_training_start(self) -> None:
        self._next_eval = (self.num_timesteps // self.eval_freq) * self.eval_freq
        if self.num_timesteps == 0:
            self.evaluate()
            self._next_eval = self.eval_freq
        else:
            self._next_eval += self.eval_freq
        self._t0 = time.perf_counter()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_eval:
            self.train_time_s += time.perf_counter() - self._t0
            self.evaluate()
            self._next_eval += self.eval_freq
            self._t0 = time.perf_counter()
        return True

    def _on_training_end(self) -> None:
        self.train_time_s += time.perf_counter() - self._t0
        if self.num_timesteps != self._last_steps:
            self.evaluate()

    def evaluate(self) -> dict[str, Any]:
        """Evaluate now, log the row and save the checkpoint; :return: the row"""
        if self.checkpoint_path is not None:
            try:
                check_writable(self.checkpoint_path.parent)
            except OSError as err:
                raise OSError(
                    err.errno,
                    f"{err.strerror}, found at the evaluation at env step {self.num_timesteps}; "
                    "the run stops here",
                ) from err
        returns, _ = evaluate_policy(
            self.model,
            self.eval_env,
            n_eval_episodes=self.n_eval_episodes,
            deterministic=True,
            return_episode_rewards=True,
        )
        r = np.asarray(returns, dtype=float)
        row: dict[str, Any] = {
            "env_steps": int(self.num_timesteps),
            "return": float(r.mean()),
            "return_std": float(r.std()),
            "return_min": float(r.min()),
            "return_max": float(r.max()),
            "train_time_s": round(self.train_time_s, 3),
        }
        for key, value in getattr(self.model, "model_stats", {}).items():
            row["model_" + key] = value
        if getattr(self.model, "on_nonfinite", None) == "drop":
            row["nonfinite_dropped"] = int(self.model.nonfinite_dropped)
        self.run_logger.log(row)
        if self.plot:
            self.run_logger.plot(band=("return_min", "return_max"))
        if self.checkpoint_path is not None:
            save_agent(self.model, self.checkpoint_path)
        self._last_steps = self.num_timesteps
        if self.verbose:
            print(f"[eval] env_steps={row['env_steps']} return={row['return']:.1f}")
        return row


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``mbrl train mbpo``."""
    p = argparse.ArgumentParser(
        prog="mbrl train mbpo",
        description="Train MBPO (a stable-baselines3 SAC subclass) and write a run directory.",
    )
    p.add_argument("--env", required=True, help="gymnasium id (built with torchrl_mbrl make_env)")
    p.add_argument("--steps", type=int, required=True, help="env steps to train for")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run directory (default runs/mbpo_<env>_s<seed>)")
    p.add_argument("--algo", choices=("mbpo", "sac"), default="mbpo", help="sac: the baseline")
    p.add_argument("--eval-freq", type=int, default=1000, help="env steps between evaluations")
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--gradient-steps", type=int, default=None, help="default: MBPO 20, SAC 1")
    p.add_argument("--learning-starts", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--n-envs", type=int, default=1)
    p.add_argument(
        "--rollout-schedule",
        type=int,
        nargs="+",
        default=None,
        help="one length, or min_epoch max_epoch min_length max_length (default 20 150 1 15)",
    )
    p.add_argument("--rollout-batch-size", type=int, default=None)
    p.add_argument("--model-train-freq", type=int, default=None)
    p.add_argument("--epoch-length", type=int, default=None)
    p.add_argument("--real-ratio", type=float, default=None)
    p.add_argument("--num-members", type=int, default=None)
    p.add_argument("--num-elites", type=int, default=None)
    p.add_argument(
        "--rollout-disagreement-threshold",
        type=float,
        default=None,
        help="EXTENSION (not original MBPO): also stop a branch where the ensemble's "
        "epistemic/aleatoric variance ratio exceeds this",
    )
    p.add_argument("--model-hidden", type=int, nargs="+", default=None, help="e.g. 200 200 200")
    p.add_argument("--model-max-epochs", type=int, default=None)
    p.add_argument("--net-arch", type=int, nargs="+", default=None, help="SAC actor/critic widths")
    p.add_argument(
        "--target-entropy",
        default=None,
        help="SAC's target_entropy: a float or 'auto' (SB3's default, -dim(action))",
    )
    p.add_argument(
        "--on-nonfinite",
        choices=("raise", "drop"),
        default="raise",
        help="MBPO: a real transition with NaN/inf stops the run (raise) or is dropped and "
        "counted (drop)",
    )
    p.add_argument("--device", default="auto")
    p.add_argument("--verbose", type=int, default=0)
    p.add_argument("--progress", action="store_true", help="show SB3's progress bar")
    return p


def make_agent(args: argparse.Namespace, env: Any, tensorboard_log: str | None = None) -> Any:
    """:return: The MBPO (or SAC) agent that ``args`` describe"""
    kwargs: dict[str, Any] = dict(
        seed=args.seed,
        batch_size=args.batch_size,
        verbose=args.verbose,
        device=args.device,
        tensorboard_log=tensorboard_log,
    )
    if args.gradient_steps is not None:
        kwargs["gradient_steps"] = args.gradient_steps
    if args.learning_starts is not None:
        kwargs["learning_starts"] = args.learning_starts
    if args.net_arch:
        kwargs["policy_kwargs"] = dict(net_arch=list(args.net_arch))
    if args.target_entropy is not None:
        te = args.target_entropy
        kwargs["target_entropy"] = te if te == "auto" else float(te)
    if args.algo == "sac":
        if args.on_nonfinite != "raise":
            raise ValueError("--on-nonfinite drop applies to MBPO only (--algo mbpo).")
        return SAC("MlpPolicy", env, **kwargs)
    kwargs["on_nonfinite"] = args.on_nonfinite
    if args.rollout_schedule is not None:
        rs = args.rollout_schedule
        kwargs["rollout_schedule"] = rs[0] if len(rs) == 1 else tuple(rs)
    for name in (
        "rollout_batch_size",
        "model_train_freq",
        "epoch_length",
        "real_ratio",
        "num_members",
        "num_elites",
        "rollout_disagreement_threshold",
    ):
        if getattr(args, name) is not None:
            kwargs[name] = getattr(args, name)
    ensemble: dict[str, Any] = {}
    if args.model_hidden:
        ensemble["hidden_sizes"] = tuple(args.model_hidden)
    if args.model_max_epochs is not None:
        ensemble["trainer_kwargs"] = dict(max_epochs=args.model_max_epochs)
    if ensemble:
        kwargs["ensemble_kwargs"] = ensemble
    # the configured (paper) settings from the first fit on, not MBPO's small-data rule
    return MBPO("MlpPolicy", env, small_data_scaling=False, **kwargs)


def cli_main(argv: Sequence[str] | None = None) -> int:
    """
    Entry point of ``mbrl train mbpo``.

    :param argv: Arguments after ``mbrl train mbpo``
    :return: Process exit code
    """
    from stable_baselines3.common.env_util import make_vec_env

    from torchrl_mbrl.envs import make_env
    from torchrl_mbrl.experiment import RunLogger

    parser = build_parser()
    args = parser.parse_args(list(argv) if argv is not None else None)
    if args.algo == "sac" and args.on_nonfinite != "raise":
        parser.error("--on-nonfinite drop applies to MBPO only (--algo mbpo)")
    out = Path(args.out or f"runs/{args.algo}_{args.env.replace('/', '_')}_s{args.seed}")
    config = {"algorithm": args.algo, **vars(args), "out": str(out)}
    run = RunLogger(out, config=config, title=f"{args.algo.upper()} {args.env} seed {args.seed}")
    env: Any
    if args.n_envs > 1:
        env = make_vec_env(lambda: make_env(args.env), n_envs=args.n_envs, seed=args.seed)
    else:
        env = make_env(args.env, seed=args.seed)
    eval_env = Monitor(make_env(args.env, seed=args.seed + 10_000))
    agent: BaseAlgorithm = make_agent(args, env)
    agent.set_logger(configure(str(out / "sb3"), ["stdout", "csv"] if args.verbose else ["csv"]))
    callback = EvalRowsCallback(
        eval_env,
        run,
        args.eval_freq,
        args.eval_episodes,
        verbose=1,
        checkpoint_path=out / "model.zip",
    )
    start = time.perf_counter()
    # the callback's last evaluation (at the end of learn) saves the final model.zip
    agent.learn(args.steps, callback=callback, progress_bar=args.progress)
    summary = {
        "env_steps": int(agent.num_timesteps),
        "final_return": run.rows[-1]["return"],
        "best_return": max(r["return"] for r in run.rows),
        "wall_time_s": round(time.perf_counter() - start, 1),
        "train_time_s": round(callback.train_time_s, 1),
    }
    atomic_write(out / "summary.json", json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return 0
