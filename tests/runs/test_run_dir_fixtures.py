"""Run directories written by an earlier release still load and resume.

``tests/fixtures/run_dirs/{pets,pilco,mbpo}`` were written by ``mbrl train`` at commit 4665031
(before the package layout changed), with tiny seeded settings. Each is copied, resumed for
one more budget unit through the CLI, and must keep its old rows unchanged and append new ones.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import pytest

from torchrl_mbrl.cli import main

FIXTURES = Path(__file__).parents[1] / "fixtures" / "run_dirs"

# algorithm -> (budget flag, budget in the fixture's config, checkpoint file)
CASES = {
    "pets": ("--episodes", 3, "agent.pt"),
    "pilco": ("--trials", 2, "agent.pt"),
    "mbpo": ("--steps", 600, "agent.zip"),
}


def _rows(run: Path) -> list[dict[str, str]]:
    with open(run / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("algo", sorted(CASES))
def test_an_old_run_directory_resumes(algo: str, tmp_path: Path) -> None:
    flag, budget, checkpoint = CASES[algo]
    run = tmp_path / algo
    shutil.copytree(FIXTURES / algo, run)
    config = json.loads((run / "config.json").read_text())
    old = _rows(run)
    assert old, "the fixture holds rows"
    # one more unit of the budget: an episode, a trial, or one MBPO epoch of env steps
    extra = config["epoch_length"] if algo == "mbpo" else 1
    assert config[flag.removeprefix("--")] == budget
    code = main(["train", algo, "--resume", str(run), flag, str(budget + extra), "--no-progress"])
    assert code == 0
    new = _rows(run)
    assert len(new) > len(old), "the resumed run appended rows"
    for before, after in zip(old, new[: len(old)], strict=True):
        # a column first logged by the new rows is blank in the old ones
        assert all(after[k] == "" for k in after.keys() - before.keys())
        timing = {k for k in before if "time" in k}
        assert {k: after[k] for k in before if k not in timing} == {
            k: v for k, v in before.items() if k not in timing
        }, "a resumed run rewrote one of the old rows"
    assert math.isfinite(float(new[-1]["return"]))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["algo"] == algo and summary["rows"] == len(new)
    written = (run / checkpoint).read_bytes()
    assert written != (FIXTURES / algo / checkpoint).read_bytes(), "no new checkpoint"
