"""MBPO under faults: NaN at collection, failing writes, env crashes, bad files, crafted pickles."""

from __future__ import annotations

import base64
import errno
import io
import json
import os
import re
import resource
import signal
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.noise import ActionNoise
from test_mbpo import tiny

from sb3_mbrl import MBPO
from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl._common.serialization import CheckpointError, save_checkpoint
from torchrl_mbrl.models import DynamicsModel

# tiny(): learning_starts=100 and model_train_freq=100, so the first model fit is at step 101


class FaultAt(gym.Wrapper):
    """Corrupts the ``step``-th call of ``env.step`` (1-based, counted over episodes).

    ``kind``: ``"obs_nan"`` / ``"obs_inf"`` (next observation), ``"reward_inf"``,
    ``"terminal_nan"`` (ends the episode there with a NaN terminal observation; the VecEnv puts
    it in ``infos["terminal_observation"]``), ``"raise"`` (the env crashes), or a callable
    run at that step.
    """

    def __init__(self, env: gym.Env, step: int, kind: str | Callable[[], None]) -> None:
        super().__init__(env)
        self.fault_step, self.kind, self.calls = step, kind, 0

    def step(self, action: Any) -> Any:
        self.calls += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.calls != self.fault_step:
            return obs, reward, terminated, truncated, info
        if callable(self.kind):
            self.kind()
        elif self.kind == "raise":
            raise RuntimeError(f"simulated env crash at step {self.calls}")
        elif self.kind == "obs_nan":
            obs = np.full_like(obs, np.nan)
        elif self.kind == "obs_inf":
            obs = obs.copy()
            obs[0] = np.inf
        elif self.kind == "reward_inf":
            reward = float("inf")
        elif self.kind == "terminal_nan":
            obs, terminated = np.full_like(obs, np.nan), True
        return obs, reward, terminated, truncated, info


class NaNNoiseAt(ActionNoise):
    """Action noise that is NaN at its ``call``-th call (the policy's action becomes NaN)."""

    def __init__(self, call: int) -> None:
        super().__init__()
        self.call, self.calls = call, 0

    def __call__(self) -> np.ndarray:
        self.calls += 1
        return np.full(1, np.nan if self.calls == self.call else 0.0, dtype=np.float32)


class Records(KVWriter):
    """Keeps every dumped dict of logged values."""

    def __init__(self) -> None:
        self.dumps: list[dict[str, Any]] = []

    def write(self, key_values: dict[str, Any], key_excluded: Any, step: int = 0) -> None:
        self.dumps.append(dict(key_values))


def pendulum(step: int, kind: str | Callable[[], None]) -> gym.Env:
    return FaultAt(gym.make("Pendulum-v1"), step, kind)


def assert_all_finite(model: MBPO) -> None:
    for name, p in [*model.policy.named_parameters(), *model.dynamics_model.named_parameters()]:
        assert torch.isfinite(p).all(), name
    rb, n = model.replay_buffer, model.replay_buffer.size()
    for arr in (rb.observations[:n], rb.next_observations[:n], rb.actions[:n], rb.rewards[:n]):
        assert np.isfinite(arr).all()


class TestNonFiniteAtCollection:
    @pytest.mark.parametrize(
        "step, kind, field",
        [
            (50, "obs_nan", "next_obs"),  # before the first model fit
            (150, "obs_nan", "next_obs"),  # after it (SAC weights went NaN here before)
            (150, "obs_inf", "next_obs"),
            (150, "reward_inf", "reward"),
            (120, "terminal_nan", "next_obs (infos['terminal_observation'])"),
        ],
    )
    def test_raise_names_env_step_field_before_anything_learns(
        self, step: int, kind: str, field: str
    ) -> None:
        model = MBPO("MlpPolicy", pendulum(step, kind), **tiny())
        message = re.escape(f"Pendulum-v1: non-finite {field} at")
        with pytest.raises(NonFiniteError, match=message) as err:
            model.learn(300)
        assert f"env step {step} " in str(err.value)
        assert model.num_timesteps == step
        assert model.replay_buffer.size() == step - 1  # nothing of the bad step was stored
        assert model._num_model_fits == (0 if step < 101 else 1)
        assert_all_finite(model)

    def test_non_finite_reset_obs_is_refused_when_acted_on(self) -> None:
        class NaNSecondReset(gym.Wrapper):
            resets = 0

            def reset(self, **kwargs: Any) -> Any:
                obs, info = self.env.reset(**kwargs)
                self.resets += 1
                return (np.full_like(obs, np.nan) if self.resets == 2 else obs), info

        env = NaNSecondReset(gym.make("Pendulum-v1", max_episode_steps=20))
        model = MBPO("MlpPolicy", env, **tiny())
        # the episode ends at step 20 (its transition is fine); step 21 starts from the NaN
        with pytest.raises(NonFiniteError, match="non-finite obs at env step 21 "):
            model.learn(50)
        assert model.replay_buffer.size() == 20

    def test_non_finite_action_is_refused(self) -> None:
        model = MBPO("MlpPolicy", "Pendulum-v1", action_noise=NaNNoiseAt(130), **tiny())
        with pytest.raises(NonFiniteError, match="non-finite action at env step 130 "):
            model.learn(300)
        assert_all_finite(model)

    def test_vec_env_error_names_the_env(self) -> None:
        env = make_vec_env(lambda: pendulum(30, "obs_nan"), n_envs=2, seed=0)
        model = MBPO("MlpPolicy", env, **tiny())
        # 2 envs: the 30th VecEnv step is env step 60
        with pytest.raises(NonFiniteError, match=r"Pendulum-v1 \(env 0 of 2\).* env step 60 "):
            model.learn(300)

    def test_drop_goes_on_and_counts(self) -> None:
        model = MBPO("MlpPolicy", pendulum(150, "obs_nan"), on_nonfinite="drop", **tiny())
        records = Records()
        model.set_logger(Logger(folder=None, output_formats=[records]))
        with pytest.warns(UserWarning, match="dropped a non-finite real transition at env step"):
            model.learn(210, log_interval=1)  # logs dumped at the episode end, step 200
        assert model.num_timesteps == 210 and model._num_model_fits == 2
        # step 150 (NaN next obs) and step 151 (acts from that NaN obs) are not stored; the
        # action of step 151, computed from the NaN obs, was replaced by a random one
        assert model.nonfinite_dropped == 2 and model.nonfinite_actions_replaced == 1
        assert model.replay_buffer.size() == 210 - 2
        assert_all_finite(model)
        logged = [d for d in records.dumps if "rollout/nonfinite_dropped" in d]
        assert logged and logged[-1]["rollout/nonfinite_dropped"] == 2

    def test_drop_on_vec_env_drops_the_whole_step(self) -> None:
        env = make_vec_env(lambda: pendulum(30, "reward_inf"), n_envs=2, seed=0)
        model = MBPO("MlpPolicy", env, on_nonfinite="drop", **tiny(learning_starts=1000))
        with pytest.warns(UserWarning, match="dropped"):
            model.learn(80)
        assert model.nonfinite_dropped == 2  # both envs' rows of the 30th VecEnv step
        assert model.replay_buffer.size() == 40 - 1
        assert np.isfinite(model.replay_buffer.rewards[: model.replay_buffer.size()]).all()

    def test_bad_option_refused(self) -> None:
        with pytest.raises(ValueError, match=r"on_nonfinite must be one of \('raise', 'drop'\)"):
            MBPO("MlpPolicy", "Pendulum-v1", on_nonfinite="skip", **tiny())


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> tuple[MBPO, Path]:
    """A short MBPO run (one model fit) and its zip."""
    model = MBPO("MlpPolicy", "Pendulum-v1", **tiny())
    model.learn(150)
    path = tmp_path_factory.mktemp("saved") / "mbpo.zip"
    model.save(path)
    return model, path


def _rewrite_zip(src: Path, dst: Path, replace: dict[str, bytes | None]) -> Path:
    """Copy ``src`` to ``dst`` with some entries replaced (bytes) or removed (``None``)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            data = replace.get(name, zin.read(name))
            if data is not None:
                zout.writestr(name, data)
    return dst


class TestAtomicSave:
    def test_failing_write_keeps_previous_zip(
        self, saved: tuple[MBPO, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        model, good = saved
        path = tmp_path / "model.zip"
        path.write_bytes(good.read_bytes())
        model.num_timesteps += 1  # this save would differ

        def disk_full(fd: int) -> None:
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(os, "fsync", disk_full)
        try:
            with pytest.raises(OSError) as err:
                model.save(path)
        finally:
            model.num_timesteps -= 1
        assert err.value.errno == errno.ENOSPC
        monkeypatch.undo()
        assert path.read_bytes() == good.read_bytes()
        assert [p.name for p in tmp_path.iterdir()] == ["model.zip"]  # no temp file left
        assert MBPO.load(path).num_timesteps == 150

    @pytest.mark.skipif(not hasattr(signal, "SIGXFSZ"), reason="needs RLIMIT_FSIZE")
    def test_file_size_limit_keeps_previous_zip(
        self, saved: tuple[MBPO, Path], tmp_path: Path
    ) -> None:
        model, good = saved
        path = tmp_path / "model.zip"
        path.write_bytes(good.read_bytes())
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
        resource.setrlimit(resource.RLIMIT_FSIZE, (path.stat().st_size // 2, hard))
        try:
            with pytest.raises(OSError) as err:
                model.save(path)
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
            signal.signal(signal.SIGXFSZ, handler)
        assert err.value.errno == errno.EFBIG
        assert path.read_bytes() == good.read_bytes()
        assert MBPO.load(path).num_timesteps == 150

    def test_save_without_suffix_and_to_a_file_object(
        self, saved: tuple[MBPO, Path], tmp_path: Path
    ) -> None:
        model, _ = saved
        model.save(tmp_path / "sub" / "agent")  # SB3 appends .zip and creates the folder
        assert MBPO.load(tmp_path / "sub" / "agent").num_timesteps == 150
        buf = io.BytesIO()
        model.save(buf)
        buf.seek(0)
        assert MBPO.load(buf).num_timesteps == 150


CLI_ARGS = [
    "--env", "Pendulum-v1", "--steps", "300", "--seed", "0", "--epoch-length", "100",
    "--eval-episodes", "1", "--gradient-steps", "1", "--learning-starts", "100",
    "--batch-size", "32", "--rollout-schedule", "1", "--rollout-batch-size", "32",
    "--model-train-freq", "100", "--ensemble-size", "2", "--elites", "1",
    "--hidden", "8", "--max-epochs", "2", "--net-arch", "8", "--no-progress",
]  # fmt: skip


def _fault_in_training_env(
    monkeypatch: pytest.MonkeyPatch, step: int, kind: str | Callable[[], None]
) -> None:
    """The CLI's training env (the first one it builds; then the evaluation env) gets a
    FaultAt."""
    import torchrl_mbrl.envs.wrappers

    make_env, built = torchrl_mbrl.envs.wrappers.make_env, []

    def faulty(env_id: str, seed: int | None = None, **kwargs: Any) -> gym.Env:
        env = make_env(env_id, seed=seed, **kwargs)
        built.append(env)
        return FaultAt(env, step, kind) if len(built) == 1 else env

    monkeypatch.setattr(torchrl_mbrl.envs.wrappers, "make_env", faulty)


class TestCLIRunDirectory:
    def test_checkpoint_at_every_evaluation_and_atomic_summary(self, tmp_path: Path) -> None:
        from sb3_mbrl.mbpo import cli_main

        out = tmp_path / "run"
        argv = [*CLI_ARGS, "--steps", "200", "--out", str(out), "--on-nonfinite", "drop"]
        assert cli_main(argv) == 0
        rows = json.loads((out / "progress.json").read_text())
        assert [r["env_steps"] for r in rows] == [100, 200]
        assert all(r["nonfinite_dropped"] == 0 for r in rows)
        summary = json.loads((out / "summary.json").read_text())
        assert summary["env_steps"] == 200
        loaded = MBPO.load(out / "agent.zip")
        assert loaded.num_timesteps == 200 and loaded.config.on_nonfinite == "drop"
        assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]

    def test_budget_shorter_than_one_epoch_is_refused_before_the_run(
        self, tmp_path: Path
    ) -> None:
        from sb3_mbrl.mbpo import cli_main

        # 50 steps with 100-step epochs would end with no evaluation row: refused up front,
        # with the flag that fixes it, and no run directory written
        out = tmp_path / "run"
        refusal = r"--steps 50 is less than one epoch.*--epoch-length 50"
        with pytest.raises(SystemExit, match=refusal):
            cli_main([*CLI_ARGS, "--steps", "50", "--out", str(out)])
        assert not out.exists()
        assert cli_main([*CLI_ARGS, "--steps", "50", "--epoch-length", "50", "--out",
                         str(out)]) == 0
        assert [r["env_steps"] for r in json.loads((out / "progress.json").read_text())] == [50]

    def test_env_crash_leaves_last_checkpoint(
        self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        from sb3_mbrl.mbpo import cli_main

        _fault_in_training_env(monkeypatch, 150, "raise")
        out = tmp_path / "run"
        with pytest.raises(RuntimeError, match="simulated env crash at step 150"):
            cli_main([*CLI_ARGS, "--out", str(out)])
        rows = json.loads((out / "progress.json").read_text())
        assert [r["env_steps"] for r in rows] == [100]
        loaded = MBPO.load(out / "agent.zip", env="Pendulum-v1")
        assert loaded.num_timesteps == 100  # the epoch-end checkpoint (mid-episode)
        assert json.loads((out / "summary.json").read_text())["env_steps"] == 100

    def test_failing_checkpoint_write_keeps_previous(
        self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        from sb3_mbrl.mbpo import cli_main

        replace, saves = os.replace, []

        def full_at_second_model_save(src: Any, dst: Any) -> None:
            if Path(dst).name == "agent.zip":
                saves.append(dst)
                if len(saves) >= 2:
                    raise OSError(errno.ENOSPC, "No space left on device")
            replace(src, dst)

        monkeypatch.setattr(os, "replace", full_at_second_model_save)
        out = tmp_path / "run"
        with pytest.raises(OSError, match="No space left"):
            cli_main([*CLI_ARGS, "--out", str(out)])
        monkeypatch.undo()
        assert MBPO.load(out / "agent.zip").num_timesteps == 100  # the checkpoint before
        assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]

    def test_dead_run_dir_found_at_next_evaluation(
        self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        from sb3_mbrl.mbpo import cli_main

        out = tmp_path / "run"
        _fault_in_training_env(monkeypatch, 50, lambda: _kill_dir(out))
        with pytest.raises(OSError, match=r"not writable.*env step 100\); the run stops here"):
            cli_main([*CLI_ARGS, "--out", str(out)])



def _kill_dir(path: Path) -> None:
    import shutil

    shutil.rmtree(path)


class TestLoadErrors:
    def test_env_id_string_builds_the_env(self, saved: tuple[MBPO, Path]) -> None:
        model, path = saved
        loaded = MBPO.load(path, env="Pendulum-v1")
        assert loaded.env is not None and loaded.env.get_attr("spec")[0].id == "Pendulum-v1"
        obs = np.zeros((2, 3), dtype=np.float32)
        np.testing.assert_array_equal(
            loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
        )
        loaded.learn(5, reset_num_timesteps=False)

    def test_truncated_zip(self, saved: tuple[MBPO, Path], tmp_path: Path) -> None:
        _, path = saved
        bad = tmp_path / "cut.zip"
        bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        with pytest.raises(CheckpointError, match="truncated or corrupt"):
            MBPO.load(bad)

    def test_damaged_entry(self, saved: tuple[MBPO, Path], tmp_path: Path) -> None:
        _, path = saved
        raw = bytearray(path.read_bytes())
        with zipfile.ZipFile(path) as archive:
            info = archive.getinfo("policy.pth")
        start = info.header_offset + 30 + len(info.filename) + len(info.extra)
        raw[start + info.compress_size // 2] ^= 0xFF
        bad = tmp_path / "damaged.zip"
        bad.write_bytes(bytes(raw))
        with pytest.raises(CheckpointError, match=r"truncated or corrupt.*policy\.pth"):
            MBPO.load(bad)

    @pytest.mark.parametrize("entry", ["data", "dynamics_model.pth", "policy.pth"])
    def test_missing_entry_named(
        self, saved: tuple[MBPO, Path], tmp_path: Path, entry: str
    ) -> None:
        _, path = saved
        bad = _rewrite_zip(path, tmp_path / "missing.zip", {entry: None})
        with pytest.raises(CheckpointError, match=f"zip entry '{entry}' missing"):
            MBPO.load(bad)

    @pytest.mark.parametrize(
        "kind, message",
        [
            ("pets", "this is a PETS file, use PETS.load"),
            ("pilco", "this is a PILCO file, use PILCO.load"),
            ("mbpo_dynamics", "use MBPO.load_dynamics_model"),
        ],
    )
    def test_other_algorithms_file(self, tmp_path: Path, kind: str, message: str) -> None:
        path = save_checkpoint({"w": torch.zeros(3)}, tmp_path / f"{kind}.pt", kind=kind)
        with pytest.raises(CheckpointError, match=message):
            MBPO.load(path)

    def test_plain_torch_file(self, tmp_path: Path) -> None:
        torch.save({"w": torch.zeros(3)}, tmp_path / "x.pt")
        with pytest.raises(CheckpointError, match="is a PyTorch file, not an MBPO zip"):
            MBPO.load(tmp_path / "x.pt")

    def test_missing_file(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="no such file"):
            MBPO.load(tmp_path / "nothing.zip")


class _Payload:
    """Unpickling this runs code: it creates ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (exec, (f"open({str(self.marker)!r}, 'w').close()",))


class TestSafeDynamicsModel:
    def _same_model(self, a: DynamicsModel, b: DynamicsModel) -> None:
        obs, act = torch.randn(8, 3), torch.randn(8, 1)
        pa = a.predict(obs.to(a.device), act.to(a.device))
        pb = b.predict(obs.to(b.device), act.to(b.device))
        for x, y in [
            (pa.next_obs_mean, pb.next_obs_mean),
            (pa.reward_mean, pb.reward_mean),
            (a.input_std, b.input_std),
            (a.elite_indices, b.elite_indices),
        ]:
            torch.testing.assert_close(y.cpu(), x.cpu())
        sa = a.trainer.optimizer.state_dict()["state"]
        sb = b.trainer.optimizer.state_dict()["state"]
        assert len(sa) > 0 and sa.keys() == sb.keys()
        torch.testing.assert_close(sb[0]["exp_avg"].cpu(), sa[0]["exp_avg"].cpu())

    def test_round_trip_pt_file(self, saved: tuple[MBPO, Path], tmp_path: Path) -> None:
        model, _ = saved
        path = model.save_dynamics_model(tmp_path / "dynamics.pt")
        loaded = MBPO.load_dynamics_model(path)
        assert isinstance(loaded, DynamicsModel) and loaded.task is not None
        self._same_model(model.dynamics_model, loaded)
        with pytest.raises(CheckpointError, match=r"not a mbpo_dynamics file: use PETS\.load"):
            MBPO.load_dynamics_model(
                save_checkpoint({"w": torch.zeros(1)}, tmp_path / "p.pt", kind="pets")
            )

    def test_round_trip_from_agent_zip(self, saved: tuple[MBPO, Path]) -> None:
        model, path = saved
        self._same_model(model.dynamics_model, MBPO.load_dynamics_model(path))

    def test_crafted_pt_file_does_not_run(self, tmp_path: Path) -> None:
        marker = tmp_path / "pwned"
        torch.save({"config": _Payload(marker), "state_dict": {}}, tmp_path / "evil.pt")
        with pytest.raises(CheckpointError, match="safe loading refuses"):
            MBPO.load_dynamics_model(tmp_path / "evil.pt")
        assert not marker.exists()

    def test_crafted_zip_entries_do_not_run(self, saved: tuple[MBPO, Path], tmp_path: Path) -> None:
        _, path = saved
        marker = tmp_path / "pwned"
        evil_pth = io.BytesIO()
        torch.save({"weight": _Payload(marker)}, evil_pth)
        data = json.loads(zipfile.ZipFile(path).read("data"))
        data["learning_rate"] = {
            ":type:": "<class 'function'>",
            ":serialized:": base64.b64encode(cloudpickle.dumps(_Payload(marker))).decode(),
        }
        evil_data = json.dumps(data).encode()
        # the pickled `data` entry is never read: the model loads, nothing runs
        only_data = _rewrite_zip(path, tmp_path / "a.zip", {"data": evil_data})
        assert isinstance(MBPO.load_dynamics_model(only_data), DynamicsModel)
        assert not marker.exists()
        # a payload in the torch entries is refused
        both = _rewrite_zip(
            path, tmp_path / "b.zip", {"data": evil_data, "dynamics_model.pth": evil_pth.getvalue()}
        )
        with pytest.raises(CheckpointError, match="safe loading refuses"):
            MBPO.load_dynamics_model(both)
        assert not marker.exists()

    def test_set_parameters_reads_only_the_torch_entries(
        self, saved: tuple[MBPO, Path], tmp_path: Path
    ) -> None:
        model, path = saved
        marker = tmp_path / "pwned"
        data = json.loads(zipfile.ZipFile(path).read("data"))
        data["learning_rate"] = {
            ":type:": "<class 'function'>",
            ":serialized:": base64.b64encode(cloudpickle.dumps(_Payload(marker))).decode(),
        }
        evil = _rewrite_zip(path, tmp_path / "evil.zip", {"data": json.dumps(data).encode()})
        fresh = MBPO("MlpPolicy", "Pendulum-v1", **tiny(seed=1))
        fresh.set_parameters(str(evil))  # the weights of an untrusted zip, data never read
        assert not marker.exists()
        for p_saved, p_fresh in zip(model.policy.parameters(), fresh.policy.parameters()):
            torch.testing.assert_close(p_fresh.cpu(), p_saved.cpu())
        self._same_model(model.dynamics_model, fresh.dynamics_model)

    def test_custom_class_must_be_named_by_the_caller(
        self, saved: tuple[MBPO, Path], tmp_path: Path
    ) -> None:
        class MyModel(DynamicsModel):
            pass

        model, _ = saved
        path = model.save_dynamics_model(tmp_path / "dynamics.pt")
        with pytest.raises(CheckpointError, match="pass dynamics_model_class=DynamicsModel"):
            MBPO.load_dynamics_model(path, dynamics_model_class=MyModel)
