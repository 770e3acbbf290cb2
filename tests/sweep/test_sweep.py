"""Sweeps: the bootstrap/Wilson intervals, trial statistics, suites, and (with Ray) a local
two-trial sweep and a trial restarted by Tune from its checkpoint."""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from torchrl_mbrl.sweep import (
    Anchor,
    Target,
    TrialSpec,
    bootstrap_ci,
    expand_trials,
    load_suite,
    parse_grid,
    suite_names,
    wilson_ci,
    write_report,
)
from torchrl_mbrl.sweep.report import trial_stats
from torchrl_mbrl.sweep.spec import Suite

# tiny PETS on Pendulum-v1: 20-step episodes, a 2 x 16 ensemble, 10 candidates
TINY_PETS = [
    "num_members=2", "num_elites=2", "hidden_sizes=[16]", "num_candidates=10", "top_k=2",
    "num_particles=2", "planning_horizon=3", "optim_steps=1", "max_episode_steps=20",
    "max_epochs=5",
]


class TestIntervals:
    def test_bootstrap_matches_the_exact_bootstrap_distribution(self):
        # n = 5: all 5**5 equally likely resamples enumerate the bootstrap distribution of
        # the mean exactly; the percentile interval is its 2.5 / 97.5 % quantiles
        x = np.array([0.0, 1.0, 2.0, 4.0, 10.0])
        means = np.array([x[list(idx)].mean() for idx in itertools.product(range(5), repeat=5)])
        lo_exact, hi_exact = np.quantile(means, [0.025, 0.975])
        mean, lo, hi = bootstrap_ci(x, n_resamples=40_000, seed=1)
        assert mean == pytest.approx(3.4)
        assert lo == pytest.approx(lo_exact, abs=0.15)
        assert hi == pytest.approx(hi_exact, abs=0.15)
        assert lo_exact < 2.0 < 5.0 < hi_exact  # the interval is not a degenerate one

    def test_bootstrap_is_seeded_and_handles_degenerate_samples(self):
        x = [3.0, 7.0, 1.0]
        assert bootstrap_ci(x, seed=3) == bootstrap_ci(x, seed=3)
        assert bootstrap_ci([2.5, 2.5, 2.5]) == (2.5, 2.5, 2.5)
        assert bootstrap_ci([4.0]) == (4.0, 4.0, 4.0)
        assert all(math.isnan(v) for v in bootstrap_ci([]))

    def test_wilson_closed_form(self):
        z2 = 1.959963984540054**2
        lo, hi = wilson_ci(3, 3)  # k = n: [n / (n + z^2), 1]
        assert lo == pytest.approx(3 / (3 + z2)) and hi == pytest.approx(1.0)
        lo, hi = wilson_ci(0, 3)
        assert lo == pytest.approx(0.0) and hi == pytest.approx(z2 / (3 + z2))


class TestTrialStats:
    def test_pets_random_episodes_do_not_count_and_window_mean(self):
        rows = [{"episode": 0, "random": True, "return": -100.0, "env_steps": 200}] + [
            {"episode": i, "random": False, "return": float(-300 + 20 * i),
             "env_steps": 200 * (i + 1)} for i in range(1, 11)
        ]
        spec = TrialSpec("pets", "Pendulum-v1", 0,
                         target=Target(key="return", threshold=-200.0, window=(6, 10)))
        s = trial_stats(spec, rows)
        assert s["target_value"] == pytest.approx(np.mean([-300 + 20 * i for i in range(6, 11)]))
        assert s["reached"] is True
        spec = TrialSpec("pets", "Pendulum-v1", 0, target=Target(key="return", threshold=-150))
        s = trial_stats(spec, rows)  # the random episode's -100 is not the learner's
        assert s["reached_budget"] == 8 and s["reached_env_steps"] == 1800
        assert s["final_return"] == -100.0 and s["best_return"] == -100.0

    def test_success_within_budget(self):
        rows = [{"trial": t, "env_steps": 40 * (t + 1), "return": 1.0,
                 "success": t == 11, "policy": "pilco" if t else "random"} for t in range(12)]
        target = Target(key="success", threshold=1.0, within=10)
        assert trial_stats(TrialSpec("pilco", "x", 0, target=target), rows)["reached"] is False
        target = Target(key="success", threshold=1.0, within=11)
        s = trial_stats(TrialSpec("pilco", "x", 0, target=target), rows)
        assert s["reached"] and s["reached_budget"] == 11

    def test_mbpo_success_rate_target(self):
        # MBPO's epoch rows carry the evaluation's success rate (0..1) for goal envs
        rows = [{"epoch": i, "env_steps": 250 * (i + 1), "return": -40.0 + 10 * i,
                 "success": s} for i, s in enumerate([0.0, 0.35, 0.95, 0.8, 1.0])]
        target = Target(key="success", threshold=0.9, within=1000)
        s = trial_stats(TrialSpec("mbpo", "FetchReach-v4", 0, target=target), rows)
        assert s["reached"] and s["reached_budget"] == 750 and s["reached_env_steps"] == 750
        assert target.describe() == "success >= 0.9 by 1000"
        target = Target.from_dict({"key": "success", "within": 1000})  # default: every episode
        assert target.threshold == 1.0 and target.describe() == "success by 1000"
        assert trial_stats(TrialSpec("mbpo", "FetchReach-v4", 0, target=target),
                           rows)["reached"] is False
        target = Target(key="success", threshold=0.9, within=500)
        assert trial_stats(TrialSpec("sac", "FetchReach-v4", 0, target=target),
                           rows)["reached"] is False


class TestSpecs:
    def test_grid_and_expand(self):
        grid = parse_grid(["planning_horizon=15,25"])
        trials = expand_trials(["pets"], ["Pendulum-v1"], [0, 1], grid=grid,
                               fixed={"episodes": 2})
        assert [t.trial_id for t in trials] == [
            "pets-Pendulum-v1-planning_horizon=15-s0", "pets-Pendulum-v1-planning_horizon=15-s1",
            "pets-Pendulum-v1-planning_horizon=25-s0", "pets-Pendulum-v1-planning_horizon=25-s1",
        ]
        assert trials[2].config().planner.planning_horizon == 25
        assert trials[2].config().episodes == 2
        assert TrialSpec.from_dict(json.loads(json.dumps(trials[3].to_dict()))) == trials[3]
        with pytest.raises(TypeError, match="did you mean 'planning_horizon'"):
            expand_trials(["pets"], ["Pendulum-v1"], [0], grid={"planing_horizon": [3]})

    def test_a_budget_shorter_than_one_epoch_is_refused(self):
        # MBPO/SAC log one evaluation row per epoch: 500 steps of 1,000-step epochs end with
        # no result (a sweep trial crashed on it), so the trial is refused when it is made
        with pytest.raises(ValueError, match="steps=500 is less than one epoch"):
            TrialSpec.make("sac", "Reacher-v5", 0, {"steps": 500})
        spec = TrialSpec.make("sac", "Reacher-v5", 0, {"steps": 500, "epoch_length": 50})
        assert spec.config().epoch_length == 50

    def test_shipped_suites_load_with_their_configs(self):
        assert {"smoke", "pets-paper", "mbpo-paper", "pilco-paper"} <= set(suite_names())
        for name in suite_names():
            suite = load_suite(name)
            assert suite.trials and suite.cost
            for a in suite.anchors:
                assert a.source
        smoke = load_suite("smoke")
        groups = {(t.algo, t.env) for t in smoke.trials}
        assert groups == {("pets", "mbrl/CartPoleSwingUp-v0"), ("pilco", "mbrl/CartPoleSwingUp-v0"),
                          ("pets", "Pendulum-v1"), ("mbpo", "InvertedPendulum-v5"),
                          ("sac", "InvertedPendulum-v5")}
        assert all(t.target is not None and sorted({s.seed for s in smoke.trials}) == [0, 1, 2]
                   for t in smoke.trials)
        sac = next(t for t in smoke.trials if t.algo == "sac").config()
        mbpo = next(t for t in smoke.trials if t.algo == "mbpo").config()
        assert not sac.model_based and sac.sac.gradient_steps == mbpo.sac.gradient_steps == 10


def test_report_from_run_dirs_without_ray(tmp_path):
    # a sweep directory written by hand: the report needs only sweep.json and the run dirs
    target = Target(key="return", threshold=0.0)
    trials = tuple(TrialSpec.make("sac", "InvertedPendulum-v5", s, {"steps": 500}, "short",
                                  target) for s in (0, 1, 2, 3))
    anchor = Anchor(algo="sac", env="InvertedPendulum-v5", value=42.0, env_steps=400,
                    source="a test's made-up anchor")
    (tmp_path / "sweep.json").write_text(json.dumps(
        {"suite": Suite("t", "", trials, (anchor,)).to_dict(), "options": {}}))
    for spec, final in zip(trials, (10.0, 20.0, -5.0, 99.0)):
        run = tmp_path / "runs" / spec.trial_id
        run.mkdir(parents=True)
        rows = [{"env_steps": 250, "return": -1.0, "wall_time_s": 1.0, "cpu_time_s": 1.0},
                {"env_steps": 500, "return": final, "wall_time_s": 2.0, "cpu_time_s": 1.5}]
        if spec.seed == 3:  # still running (half its budget): left out of the statistics
            rows = rows[:1]
        (run / "progress.json").write_text(json.dumps(rows))
    files = write_report(tmp_path)
    row = next(csv.DictReader(files["summary_csv"].open()))
    assert row["finished"] == "3" and row["trials"] == "4"
    assert row["n_seeds"] == "3" and row["success_k"] == "2"
    assert float(row["final_return_mean"]) == pytest.approx(25 / 3)
    assert float(row["final_return_lo"]) <= 25 / 3 <= float(row["final_return_hi"])
    md = files["report_md"].read_text()
    assert "2/3" in md
    # the anchor at 400 steps sits beside our returns there (the rows at 250 steps: -1)
    assert "| sac | `InvertedPendulum-v5` | short | 400 | 42 | -1.0 (n=3) | a test's" in md
    assert "| sac-InvertedPendulum-v5-short-s3 | 3 | no |" in md
    assert files["curves_png"].stat().st_size > 1000


def test_cli_without_ray_names_the_extra(monkeypatch, capsys):
    import sys

    from torchrl_mbrl.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(SystemExit, match=r'pip install -e "\.\[sweep\]"'):
        main(["sweep", "pets", "--env", "Pendulum-v1", "--out", "unused"])


def test_report_of_a_single_run_dir_goes_to_the_per_run_report(tmp_path, capsys):
    from torchrl_mbrl.cli import main

    # a run directory (progress.json with lens rows, no sweep.json): mbrl report writes the
    # run's lens report into it (diagnostics.report.report_run), not a sweep's summary
    rows = [{"episode": i, "env_steps": 100 * i, "fidelity/fresh_mse": 1.0 / i,
             "decision/exploitation_gap": 2.0 * i} for i in (1, 2, 3)]
    (tmp_path / "progress.json").write_text(json.dumps(rows))
    assert main(["report", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "lenses.md" in out and "lens_fidelity.png" in out and "lens_decision.png" in out
    assert "lens_uncertainty.png" not in out  # no uncertainty key logged: no figure
    assert "fidelity/fresh_mse" in (tmp_path / "lenses.md").read_text()
    assert (tmp_path / "lens_fidelity.png").stat().st_size > 1000
    assert (tmp_path / "lens_decision.png").stat().st_size > 1000
    assert not (tmp_path / "summary.csv").exists() and not (tmp_path / "report.md").exists()
    # neither a sweep nor a run directory: refused
    with pytest.raises(SystemExit):
        main(["report", str(tmp_path / "nothing-here")])


# -- with Ray ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.tune")
    # as run_sweep does: the trials run at the test's priority, not Ray's default nice +15
    # (which starves them whenever anything else runs on the machine)
    niceness = os.environ.get("RAY_worker_niceness")
    os.environ["RAY_worker_niceness"] = "0"
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(Path(__file__).resolve().parents[2])}})
    yield ray
    ray.shutdown()
    if niceness is None:
        os.environ.pop("RAY_worker_niceness", None)
    else:
        os.environ["RAY_worker_niceness"] = niceness


@pytest.mark.slow
def test_two_trial_sweep_restarts_a_failed_trial_and_writes_the_report(
    local_ray, tmp_path, monkeypatch
):
    # one sweep, two tiny PETS trials; the test hook makes the first trial to checkpoint
    # raise once, and Tune (--max-failures 1) restarts it from that checkpoint
    import torchrl_mbrl
    from torchrl_mbrl.pets import PETS
    from torchrl_mbrl.sweep import FAIL_ONCE_ENV, sweep_cli

    marker = tmp_path / "failed_once"
    monkeypatch.setenv(FAIL_ONCE_ENV, str(marker))
    out = tmp_path / "sweep"
    code = sweep_cli(["pets", "--env", "Pendulum-v1", "--seeds", "0", "1", "--set",
                      "episodes=3", *TINY_PETS, "--threshold=-1e9", "--max-failures", "1",
                      "--out", str(out), "--verbose", "0"])
    assert code == 0 and marker.exists()
    failed = marker.read_text()
    restored = {}
    for result in (out / "tune").glob("pets-*/result.json"):
        last = json.loads(result.read_text().splitlines()[-1])
        restored[last["run"]] = last["restored_at"]
    # the failed trial resumed at the checkpoint after planned episode 1; the other never did
    assert restored == {failed: 1, ({"pets-Pendulum-v1-s0", "pets-Pendulum-v1-s1"} - {failed}
                                    ).pop(): -1}
    for seed in (0, 1):
        run = out / "runs" / f"pets-Pendulum-v1-s{seed}"
        with (run / "progress.csv").open() as f:
            episodes = [int(r["episode"]) for r in csv.DictReader(f)]
        assert episodes == [0, 1, 2, 3]  # random episode 0, planned 1-3: none lost or doubled
        # ... and the resumed run is the uninterrupted one (the trainer's resume is exact)
        info = json.loads((run / "trial.json").read_text())
        # the Ray worker imported this checkout's package
        assert Path(info["code"]) == Path(torchrl_mbrl.__file__).parent
        spec = TrialSpec.from_dict(info)
        ref = PETS("Pendulum-v1", spec.config(), seed=seed).learn(3).history
        got = json.loads((run / "progress.json").read_text())
        assert [r["return"] for r in got] == pytest.approx([r["return"] for r in ref])
    row = next(csv.DictReader((out / "summary.csv").open()))
    assert row["algo"] == "pets" and row["n_seeds"] == "2" and row["success_k"] == "2"
    assert (out / "curves.png").stat().st_size > 1000
    assert "pets" in (out / "report.md").read_text()
    # a second sweep into the same directory is refused; --resume of the finished one is a no-op
    with pytest.raises(FileExistsError, match="--resume"):
        sweep_cli(["pets", "--env", "Pendulum-v1", "--seeds", "0", "--out", str(out)])


def test_benchmark_scripts_build_their_trials():
    # the return benchmarks are front-ends over the sweep: their trials' configs build
    import argparse
    import runpy

    root = Path(__file__).resolve().parents[2] / "examples" / "benchmarks"
    ns = runpy.run_path(str(root / "mbpo_inverted_pendulum.py"))
    trials = ns["_COMMON"]["variant_trials"]("InvertedPendulum-v5", 3000, [0, 1], ns["VARIANTS"],
                                             threshold=950)
    by_setting = {t.setting: t.config() for t in trials if t.seed == 0}
    assert not by_setting["sac_default"].model_based
    assert by_setting["sac_default"].sac.gradient_steps == 1
    assert by_setting["mbpo_paper"].sac.gradient_steps == 10
    ns = runpy.run_path(str(root / "pets_returns.py"))
    args = argparse.Namespace(envs=["Pendulum-v1"], optimizers=["cem", "icem"], seeds=[0],
                              episodes=None, icem_budget=1 / 3)
    cem, icem = ns["trials"](args)
    assert icem.config().planner.num_candidates < cem.config().planner.num_candidates
    assert cem.target.window == (6, 10)
    ns = runpy.run_path(str(root / "pets_terminal_value.py"))
    args = argparse.Namespace(envs=["Reacher-v5"], seeds=[0], values=["none", "sac_branches"],
                              episodes=None, sac_baseline=True, sac_steps={"Reacher-v5": 500},
                              sac_eval_every=50, value_set={}, pets_set={"planning_horizon": 5})
    base, value, sac = ns["trials"](args)
    assert base.config().value.terminal_value == "none"
    assert value.config().value.value_branches == 400
    assert base.config().planner.planning_horizon == value.config().planner.planning_horizon == 5
    assert sac.config().epoch_length == 50 and not sac.config().model_based


def test_fetch_reach_example_builds_its_sweep():
    # examples/mbpo_fetch_reach.py is a front-end over the sweep: parse, build, no run
    import runpy

    root = Path(__file__).resolve().parents[2] / "examples"
    ns = runpy.run_path(str(root / "mbpo_fetch_reach.py"))
    args, suite = ns["suite"](["--seeds", "0", "1", "--steps", "3000", "--eval-episodes", "4",
                               "--out", "unused", "--address", "auto"])
    assert args.address == "auto" and args.max_failures == 1 and not args.resume
    assert [t.trial_id for t in suite.trials] == [
        "mbpo-FetchReach-v4-mbpo_her-s0", "mbpo-FetchReach-v4-mbpo_her-s1",
        "sac-FetchReach-v4-sac_her-s0", "sac-FetchReach-v4-sac_her-s1",
    ]
    mbpo, sac = suite.trials[0].config(), suite.trials[2].config()
    for config in (mbpo, sac):  # the FetchReach-v4 preset's HER agents
        assert config.policy == "MultiInputPolicy" and config.sac.her
        assert config.steps == 3000 and config.eval_episodes == 4
    assert mbpo.model_based and mbpo.sac.gradient_steps == 10
    assert not sac.model_based and sac.sac.gradient_steps == 1
    target = suite.trials[0].target
    assert (target.key, target.threshold, target.within) == ("success", 0.9, 3000)
    # the round trip through sweep.json keeps the trials
    assert Suite.from_dict(json.loads(json.dumps(suite.to_dict()))) == suite
    _, same_g = ns["suite"](["--variants", "sac_her_same_g", "--threshold", "0.5"])
    assert same_g.trials[0].config().sac.gradient_steps == 10
    assert same_g.trials[0].target.threshold == 0.5


def test_benchmarks_and_mbrl_sweep_share_the_ray_options():
    import argparse

    from torchrl_mbrl.sweep.bench import add_sweep_arguments
    from torchrl_mbrl.sweep.run import add_ray_arguments, ray_options

    bench, cli = argparse.ArgumentParser(), argparse.ArgumentParser()
    add_sweep_arguments(bench, "out")
    add_ray_arguments(cli)
    argv = ["--address", "ray://head:10001", "--cpus-per-trial", "2", "--gpus-per-trial",
            "0.5", "--max-concurrent", "3", "--device", "cuda:0"]
    got, want = ray_options(bench.parse_args(argv)), ray_options(cli.parse_args(argv))
    assert got.pop("max_failures") == 1 and want.pop("max_failures") == 0  # benchmarks retry
    assert got == want and got["address"] == "ray://head:10001" and got["gpus_per_trial"] == 0.5


@pytest.mark.slow
def test_suite_file_runs_unchanged_on_a_cluster_joined_by_address(tmp_path, monkeypatch):
    # `mbrl sweep --suite FILE --address HOST:PORT`: a Ray cluster of its own (free ports)
    # whose processes do not have this checkout on their PYTHONPATH, so a worker imports it
    # only through the runtime_env py_modules that run_sweep ships
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.tune")
    from ray.cluster_utils import Cluster

    import torchrl_mbrl
    from torchrl_mbrl.sweep import sweep_cli

    if ray.is_initialized():  # the module's local instance: this test joins another one
        ray.shutdown()
    monkeypatch.delenv("PYTHONPATH", raising=False)
    monkeypatch.chdir(tmp_path)  # Ray also puts the driver's working directory on sys.path
    monkeypatch.setenv("RAY_worker_niceness", "0")
    overrides = "\n".join(f"{k} = {v}" for k, v in (
        item.replace("[16]", "[16,]").split("=") for item in TINY_PETS))
    suite = tmp_path / "tiny.toml"
    suite.write_text(f'name = "tiny"\ncost = "seconds"\n[[group]]\nalgo = "pets"\n'
                     f'env = "Pendulum-v1"\nseeds = [0]\nsetting = "tiny"\n'
                     f'[group.overrides]\nepisodes = 1\n{overrides}\n'
                     f'[group.target]\nkey = "return"\nthreshold = -1e9\n')
    cluster = Cluster(initialize_head=True,
                      head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        out = tmp_path / "sweep"
        assert sweep_cli(["--suite", str(suite), "--address", cluster.address, "--out",
                          str(out), "--verbose", "0"]) == 0
    finally:
        ray.shutdown()
        cluster.shutdown()
    run = out / "runs" / "pets-Pendulum-v1-tiny-s0"
    code = Path(json.loads((run / "trial.json").read_text())["code"])
    assert "py_modules_files" in code.parts[-3] and code.name == "torchrl_mbrl"
    assert code != Path(torchrl_mbrl.__file__).parent
    assert [r["episode"] for r in json.loads((run / "progress.json").read_text())] == [0, 1]
    row = next(csv.DictReader((out / "summary.csv").open()))
    assert row["finished"] == "1" and row["success_k"] == "1"
