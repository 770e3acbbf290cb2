"""The one contract PETS, PILCO and MBPO share, checked alike for the three.

Config objects (presets by env id, ``config.json`` round trip, "did you mean" errors),
``learn(n)`` returning the agent with its rows at ``history``, the run directory's files,
save/load giving the same actions, resuming a run directory (Python and ``mbrl train
--resume``) without lost or duplicated rows, and same-seed determinism.

Every per-algorithm fact lives in :data:`CASES`; a test body never names an algorithm.
The algorithm files keep their own deeper tests (SIGKILL-and-resume, learning); this file
asserts only what all three promise.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from torchrl_mbrl.cli import main as mbrl_main
from torchrl_mbrl.envs import make_env

RUN_FILES = ("config.json", "progress.csv", "progress.json", "learning_curve.png", "summary.json")
SHARED_KEYS = ("env_steps", "return", "wall_time_s", "cpu_time_s")


def _obs_batch(env_id: str, n: int = 5) -> np.ndarray:
    """``n`` observations drawn (seeded) from the env's observation space, ``[n, o]``."""
    space = make_env(env_id).observation_space
    space.seed(0)
    return np.stack([space.sample() for _ in range(n)]).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Case:
    """What the contract tests need to know about one algorithm."""

    algo: str  # ``mbrl train ALGO`` and ``XConfig.algo``
    agent_path: str  # "module:Class"
    config_path: str  # "module:ConfigClass"
    env_id: str
    tiny: dict[str, Any]  # flat config overrides that keep a run to seconds
    budget_key: str  # the config field learn() / --<budget> counts
    unit_key: str  # the history rows' index
    checkpoint: str  # the checkpoint's name in a run directory
    budget: int  # a small learn(n) budget ...
    rows_for: Callable[[int], int]  # ... and the rows a fresh agent has after learn(n)
    make: Callable[..., Any]  # (cls, env_id, **kwargs) -> agent
    actions: Callable[[Any, np.ndarray], np.ndarray]  # agent, obs [B, o] -> actions [B, a]
    modules: Callable[[Any], dict[str, torch.nn.Module]]  # the learned parameters
    typo: tuple[str, str]  # a misspelt option and the option the error must name
    load_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def agent_cls(self) -> Any:
        module, name = self.agent_path.split(":")
        return getattr(importlib.import_module(module), name)

    @property
    def config_cls(self) -> Any:
        module, name = self.config_path.split(":")
        return getattr(importlib.import_module(module), name)

    def build(self, **kwargs: Any) -> Any:
        """A tiny agent on :attr:`env_id` (``kwargs`` override seed/out_dir/options)."""
        kwargs = {"seed": 0, **self.tiny, **kwargs}
        return self.make(self.agent_cls, self.env_id, **kwargs)


CASES = [
    Case(
        algo="pets",
        agent_path="torchrl_mbrl.pets:PETS",
        config_path="torchrl_mbrl.pets:PETSConfig",
        env_id="Pendulum-v1",
        tiny=dict(
            max_episode_steps=8, initial_episodes=1, num_members=3, num_elites=2,
            hidden_sizes=(16,), planning_horizon=4, optim_steps=2, num_candidates=12, top_k=3,
            num_particles=2, max_epochs=3, trainer_kwargs={"min_steps": 0}, progress=False,
        ),
        budget_key="episodes",
        unit_key="episode",
        checkpoint="agent.pt",
        budget=1,
        rows_for=lambda n: n + 1,  # the random episode is a row too, not counted in n
        make=lambda cls, env_id, **kw: cls(env_id, **kw),
        actions=lambda agent, obs: np.stack([agent.predict(o) for o in obs]),
        modules=lambda agent: {"model": agent.model},
        typo=("num_particle", "num_particles"),
        load_kwargs={"progress": False},
    ),
    Case(
        algo="pilco",
        agent_path="torchrl_mbrl.pilco.trainer:PILCO",
        config_path="torchrl_mbrl.pilco.trainer:PILCOConfig",
        env_id="Pendulum-v1",
        tiny=dict(
            num_basis=5, opt_iters=2, horizon=10, gp_kwargs={"fit_iters": 10}, progress=False
        ),
        budget_key="trials",
        unit_key="trial",
        checkpoint="agent.pt",
        budget=1,
        rows_for=lambda n: n + 1,  # trial 0 is the random rollout(s)
        make=lambda cls, env_id, **kw: cls(env_id, **kw),
        actions=lambda agent, obs: np.stack([agent.act(o) for o in obs]),
        modules=lambda agent: {"controller": agent.controller},
        typo=("num_basi", "num_basis"),
        load_kwargs={"progress": False},
    ),
    Case(
        algo="mbpo",
        agent_path="sb3_mbrl.mbpo:MBPO",
        config_path="sb3_mbrl.mbpo:MBPOConfig",
        env_id="Pendulum-v1",
        tiny=dict(
            epoch_length=100, learning_starts=50, gradient_steps=1, batch_size=32,
            net_arch=(16, 16), rollout_schedule=(1, 1, 1, 1), rollout_batch_size=64,
            model_train_freq=50, num_members=3, num_elites=2, hidden_sizes=(16, 16),
            max_epochs=3, trainer_kwargs={"min_steps": 0}, eval_episodes=1, progress=False,
        ),
        budget_key="steps",
        unit_key="epoch",
        checkpoint="agent.zip",
        budget=100,
        rows_for=lambda n: n // 100,  # one row per epoch_length env steps
        make=lambda cls, env_id, **kw: cls("MlpPolicy", env_id, device="cpu", **kw),
        actions=lambda agent, obs: agent.predict(obs, deterministic=True)[0],
        modules=lambda agent: {"policy": agent.policy},
        typo=("epoch_lenght", "epoch_length"),
        load_kwargs={"device": "cpu"},
    ),
]


@pytest.fixture(params=CASES, ids=[c.algo for c in CASES], scope="module")
def case(request: pytest.FixtureRequest) -> Case:
    return request.param


@pytest.fixture(scope="module")
def run(case: Case, tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Path]:
    """One tiny run with a run directory, shared by the read-only checks."""
    out = tmp_path_factory.mktemp(f"{case.algo}_run") / "run"
    agent = case.build(out_dir=out)
    returned = agent.learn(case.budget)
    assert returned is agent  # learn(n) returns the agent itself (SB3 style)
    return agent, out


def _indices(rows: list[dict[str, Any]], key: str) -> list[int]:
    return [int(r[key]) for r in rows]


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _assert_run_dir(run_dir: Path, case: Case, num_rows: int) -> list[dict[str, Any]]:
    """The run directory's files exist and its rows (csv == json) are indices 0..n-1 once."""
    for name in (*RUN_FILES, case.checkpoint):
        assert (run_dir / name).is_file(), f"{case.algo}: {name} missing in {run_dir}"
    rows = json.loads((run_dir / "progress.json").read_text())
    assert _indices(rows, case.unit_key) == list(range(num_rows))
    csv_rows = _csv_rows(run_dir / "progress.csv")
    assert [int(float(r[case.unit_key])) for r in csv_rows] == list(range(num_rows))
    assert [float(r["env_steps"]) for r in csv_rows] == [float(r["env_steps"]) for r in rows]
    return rows


def _state(agent: Any, case: Case) -> dict[str, torch.Tensor]:
    return {
        f"{name}.{k}": v.detach().cpu().clone()
        for name, module in case.modules(agent).items()
        for k, v in module.state_dict().items()
    }


class TestConfig:
    def test_config_class_declares_its_algorithm(self, case: Case) -> None:
        assert case.config_cls.algo == case.algo
        assert case.agent_cls.algo_name == case.algo
        assert case.agent_cls.checkpoint_name == case.checkpoint
        fields = case.config_cls.leaf_paths()
        assert case.budget_key in fields and "progress" in fields
        assert case.config_cls().progress is True  # progress bar on by default, for all three

    def test_bare_constructor_uses_the_env_preset(self, case: Case) -> None:
        agent = case.make(case.agent_cls, case.env_id)
        assert type(agent.config) is case.config_cls
        assert agent.config == case.config_cls.for_env(case.env_id)
        assert agent.env_id == case.env_id and agent.seed is None
        assert torch.device(agent.device) == torch.device("cpu")

    def test_overrides_reach_the_config(self, case: Case) -> None:
        agent = case.build(seed=3)
        assert agent.config == case.config_cls.for_env(case.env_id).replace(**case.tiny)
        assert agent.seed == 3

    def test_unknown_override_names_the_closest_option(self, case: Case) -> None:
        typo, closest = case.typo
        with pytest.raises(TypeError, match=f"did you mean '{closest}'"):
            case.build(**{typo: 1})
        with pytest.raises(TypeError, match="did you mean 'progress'"):
            case.build(progres=False)


class TestLearn:
    def test_learn_returns_self_with_the_shared_row_keys(self, case: Case) -> None:
        agent = case.build()
        assert agent.learn(case.budget) is agent
        rows = agent.history
        assert len(rows) == case.rows_for(case.budget)
        assert _indices(rows, case.unit_key) == list(range(len(rows)))
        for row in rows:
            missing = [k for k in (*SHARED_KEYS, case.unit_key) if k not in row]
            assert not missing, f"{case.algo} row {row} lacks {missing}"
            assert np.isfinite(float(row["return"]))
        steps = [r["env_steps"] for r in rows]
        assert steps == sorted(steps) and steps[-1] > 0
        assert agent.out_dir is None

    def test_same_seed_same_run(self, case: Case, run: tuple[Any, Path]) -> None:
        # the shared run wrote a run directory; that must not change the run itself
        first, _ = run
        second = case.build().learn(case.budget)
        keys = ("env_steps", "return")
        assert [[r[k] for k in keys] for r in second.history] == [
            [r[k] for k in keys] for r in first.history
        ]
        a, b = _state(first, case), _state(second, case)
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), f"{case.algo}: {k} differs between same-seed runs"


class TestRunDirectory:
    def test_files_rows_and_summary(self, case: Case, run: tuple[Any, Path]) -> None:
        agent, out = run
        rows = _assert_run_dir(out, case, case.rows_for(case.budget))
        assert rows == json.loads(json.dumps(agent.history))  # progress.json == history
        summary = json.loads((out / "summary.json").read_text())
        assert summary["algo"] == case.algo and summary["env_id"] == case.env_id
        assert summary["rows"] == len(rows)
        assert summary["env_steps"] == rows[-1]["env_steps"]

    def test_config_json_is_the_config(self, case: Case, run: tuple[Any, Path]) -> None:
        agent, out = run
        saved = json.loads((out / "config.json").read_text())
        assert saved == agent.config.to_dict()
        assert case.config_cls.from_dict(saved) == agent.config

    def test_save_load_gives_the_same_actions(
        self, case: Case, run: tuple[Any, Path], tmp_path: Path
    ) -> None:
        agent, _ = run
        path = Path(agent.save(tmp_path / case.checkpoint) or tmp_path / case.checkpoint)
        loaded = case.agent_cls.load(path, **case.load_kwargs)
        assert loaded.out_dir is None  # a file: no run directory unless out_dir= is given
        assert loaded.config == agent.config  # rebuilt from the saved config dict
        assert loaded.history == agent.history and loaded.budget_done == agent.budget_done
        obs = _obs_batch(case.env_id)
        # both act from the state saved in the file (PETS' planner stream and warm start)
        np.testing.assert_array_equal(case.actions(loaded, obs), case.actions(agent, obs))

    def test_load_of_the_run_dir_continues_its_rows(
        self, case: Case, run: tuple[Any, Path], tmp_path: Path
    ) -> None:
        _, out = run
        copy = tmp_path / "run"
        shutil.copytree(out, copy)
        before = case.rows_for(case.budget)
        loaded = case.agent_cls.load(copy, **case.load_kwargs)
        assert loaded.out_dir == copy and len(loaded.history) == before
        assert loaded.learn(case.budget) is loaded
        after = len(loaded.history)
        assert after > before
        rows = _assert_run_dir(copy, case, after)
        assert _indices(loaded.history, case.unit_key) == _indices(rows, case.unit_key)
        assert case.agent_cls.load(copy, **case.load_kwargs).budget_done == loaded.budget_done


def _cli_flags(config_cls: Any, overrides: dict[str, Any]) -> list[str]:
    """``overrides`` as ``mbrl train`` flags, from the config's own generated parser.

    Options without a flag (``cli=False``, e.g. dicts) are left out.
    """
    parser = argparse.ArgumentParser()
    config_cls.add_arguments(parser)
    flags = {a.dest: a for a in parser._actions}
    argv: list[str] = []
    for name, value in overrides.items():
        action = flags.get(name)
        if action is None:
            continue
        if isinstance(action, argparse.BooleanOptionalAction):
            argv.append(action.option_strings[0 if value else 1])
        elif isinstance(value, (tuple, list)):
            argv += [action.option_strings[0], *map(str, value)]
        elif isinstance(value, dict):
            argv += [action.option_strings[0], json.dumps(value)]
        else:
            argv += [action.option_strings[0], "none" if value is None else str(value)]
    return argv


def _cli_overrides(config_cls: Any, overrides: dict[str, Any]) -> dict[str, Any]:
    parser = argparse.ArgumentParser()
    config_cls.add_arguments(parser)
    dests = {a.dest for a in parser._actions}
    return {k: v for k, v in overrides.items() if k in dests}


def test_cli_writes_the_run_dir_and_resume_continues_it(case: Case, tmp_path: Path) -> None:
    out = tmp_path / "cli"
    flag = "--" + case.budget_key.replace("_", "-")
    argv = ["train", case.algo, "--env", case.env_id, "--seed", "0", "--out", str(out),
            "--threads", "0", *_cli_flags(case.config_cls, case.tiny)]  # fmt: skip
    assert mbrl_main([*argv, flag, str(case.budget)]) == 0
    first = case.rows_for(case.budget)
    _assert_run_dir(out, case, first)
    # the CLI builds the agent Python builds: the env's preset plus the flags given
    expected = case.config_cls.for_env(case.env_id).replace(
        **_cli_overrides(case.config_cls, case.tiny), **{case.budget_key: case.budget}
    )
    assert json.loads((out / "config.json").read_text()) == expected.to_dict()

    total = 2 * case.budget
    resumed = ["train", case.algo, "--resume", str(out), "--no-progress"]
    assert mbrl_main([*resumed, flag, str(total)]) == 0
    rows = _assert_run_dir(out, case, len(json.loads((out / "progress.json").read_text())))
    assert len(rows) > first
    loaded = case.agent_cls.load(out, **case.load_kwargs)
    assert loaded.budget_done == total
    # a finished run stays finished: resuming it again adds no row
    assert mbrl_main([*resumed, flag, str(total)]) == 0
    assert len(json.loads((out / "progress.json").read_text())) == len(rows)
