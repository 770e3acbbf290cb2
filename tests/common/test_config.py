"""The shared config machinery: overrides, presets, JSON round trip, CLI flags, seeds, resume."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any, ClassVar, Literal

import pytest

from torchrl_mbrl._common.config import Config, option, spawn_seeds
from torchrl_mbrl.runs.run_dir import RunDirMixin, train_cli


@dataclasses.dataclass
class _Inner(Config):
    width: int = option(200, help="hidden width")
    sizes: tuple[int, ...] = option((8, 8), help="layer sizes")


@dataclasses.dataclass
class _Cfg(Config):
    algo: ClassVar[str] = "toy"
    presets: ClassVar[dict[str, dict[str, Any]]] = {"Small-v0": {"width": 3, "episodes": 2}}
    episodes: int = option(4, help="episodes")
    rate: float = option(0.5, help="a rate")
    mode: Literal["a", "b"] = option("a", help="a mode")
    cap: int | None = option(None, help="optional cap")
    progress: bool = option(True, help="progress bar")
    extra: dict = option(default_factory=dict, help="extra", cli=False)
    inner: _Inner = option(default_factory=_Inner, help="the inner part")


class TestConfig:
    def test_flat_and_nested_overrides(self) -> None:
        cfg = _Cfg().replace(width=3, episodes=7)
        assert (cfg.inner.width, cfg.episodes) == (3, 7)
        assert _Cfg().replace(inner={"width": 5}).inner.width == 5
        assert _Cfg().inner.width == 200  # the default object is untouched

    def test_unknown_option_names_closest(self) -> None:
        with pytest.raises(TypeError, match="did you mean 'episodes'"):
            _Cfg().replace(episode=3)
        with pytest.raises(TypeError, match="no option 'nope'"):
            _Cfg.from_dict({"nope": 1})

    def test_json_round_trip_restores_types(self) -> None:
        cfg = _Cfg().replace(sizes=[4, 5], rate=1, cap=3)
        back = _Cfg.from_dict(json.loads(json.dumps(cfg.to_dict())))
        assert back == cfg and isinstance(back.inner.sizes, tuple)
        assert isinstance(back.rate, float)

    def test_literal_checked(self) -> None:
        with pytest.raises(ValueError, match="mode"):
            _Cfg().replace(mode="c")

    def test_presets(self) -> None:
        assert _Cfg.for_env("Small-v0") == _Cfg.preset("Small-v0") != _Cfg()
        assert _Cfg.for_env("Other-v0") == _Cfg()
        with pytest.raises(KeyError, match="Small-v0"):
            _Cfg.preset("Other-v0")

    def test_cli_flags_come_from_fields(self) -> None:
        p = argparse.ArgumentParser()
        _Cfg.add_arguments(p)
        args = p.parse_args(["--width", "9", "--sizes", "1", "2", "--no-progress",
                             "--mode", "b", "--cap", "none"])
        assert _Cfg.overrides_from_args(args) == {
            "width": 9, "sizes": [1, 2], "progress": False, "mode": "b", "cap": None,
        }
        assert _Cfg.overrides_from_args(p.parse_args([])) == {}
        cfg = _Cfg().replace(**_Cfg.overrides_from_args(args))
        assert cfg.inner.sizes == (1, 2) and cfg.progress is False
        with pytest.raises(SystemExit):
            p.parse_args(["--extra", "{}"])  # cli=False: no flag

    def test_duplicate_leaf_names_refused(self) -> None:
        @dataclasses.dataclass
        class Twice(Config):
            width: int = option(1)
            inner: _Inner = option(default_factory=_Inner)

        with pytest.raises(TypeError, match="declared twice"):
            Twice.leaf_paths()


class TestSeeds:
    def test_streams_distinct_and_stable(self) -> None:
        names = ["env", "model", "model_env", "planner", "random"]
        s = spawn_seeds(1, names)
        assert len(set(s.values())) == len(names)
        assert spawn_seeds(1, names) == s
        assert spawn_seeds(1, [*names, "new"])["planner"] == s["planner"]
        assert spawn_seeds(2, names) != s
        assert set(spawn_seeds(None, names).values()) == {None}
        with pytest.raises(ValueError):
            spawn_seeds(0, ["a", "a"])


class _Toy(RunDirMixin):
    """A counter agent: each episode's return is its index; checkpoint = JSON of the state."""

    algo_name, checkpoint_name, budget_unit = "toy", "agent.json", "episodes"

    def __init__(self, config: _Cfg, out_dir: Path | None, rows: Any = None) -> None:
        self.config, self.env_id, self.seed = config, "Small-v0", 0
        self.done = 0 if rows is None else len(rows)
        self._open_run_dir(out_dir, config.to_dict(), title="toy", rows=rows)

    @property
    def budget_done(self) -> int:
        return self.done

    def learn(self, n: int) -> _Toy:
        for _ in range(n):
            self._log_row({"episode": self.done, "env_steps": 10 * (self.done + 1),
                           "return": float(self.done)})
            self.done += 1
            self.write_checkpoint()
        return self

    def save(self, path: Path) -> Path:
        path.write_text(json.dumps({"config": self.config.to_dict(), "rows": self.history}))
        return path

    @classmethod
    def from_config(cls, env: str, config: _Cfg, *, seed: int | None = None,
                    device: str = "cpu", out_dir: Path | None = None,
                    overwrite: bool = False) -> _Toy:
        return cls(config, out_dir)

    @classmethod
    def load(cls, path: Path) -> _Toy:
        state = json.loads(cls.checkpoint_file(path).read_text())
        return cls(_Cfg.from_dict(state["config"]), Path(path), rows=state["rows"])


class TestRunDir:
    def _cli(self, argv: list[str]) -> int:
        return train_cli(
            argv, prog="toy", description="toy", config_cls=_Cfg, default_env="Small-v0",
            budget_field="episodes",
            build=lambda args, cfg, out: _Toy(cfg, out),
            resume=lambda args, run_dir: _Toy.load(run_dir),
        )

    def test_run_dir_files_and_resume_without_duplicates(self, tmp_path: Path) -> None:
        out = tmp_path / "run"
        assert self._cli(["--out", str(out), "--episodes", "2"]) == 0
        names = {p.name for p in out.iterdir()}
        assert {"config.json", "progress.csv", "progress.json", "learning_curve.png",
                "summary.json", "agent.json"} <= names
        # a crash after a row was logged but before its checkpoint: the extra row goes
        rows = json.loads((out / "progress.json").read_text())
        (out / "progress.json").write_text(json.dumps([*rows, {"episode": 99}]))
        with pytest.raises(SystemExit):
            self._cli(["--resume", str(out), "--width", "3"])  # config flags refused
        assert self._cli(["--resume", str(out), "--episodes", "5"]) == 0
        rows = json.loads((out / "progress.json").read_text())
        assert [r["episode"] for r in rows] == [0, 1, 2, 3, 4]
        assert len((out / "progress.csv").read_text().splitlines()) == 6
        summary = json.loads((out / "summary.json").read_text())
        assert summary["episodes"] == 5 and summary["best_return"] == 4.0

    def test_preset_is_the_cli_default(self, tmp_path: Path) -> None:
        out = tmp_path / "run"
        self._cli(["--out", str(out)])  # the Small-v0 preset: 2 episodes, width 3
        cfg = json.loads((out / "config.json").read_text())
        assert cfg["episodes"] == 2 and cfg["inner"]["width"] == 3
