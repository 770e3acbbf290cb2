"""torchrl_mbrl._common.serialization: atomic writes under failing disks, safe kind-tagged
checkpoints."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_mbrl._common.serialization import (
    CheckpointError,
    atomic_write,
    check_writable,
    checkpoint_version,
    load_checkpoint,
    save_checkpoint,
)


class TestAtomicWrite:
    def test_error_inside_keeps_previous_and_leaves_no_temp(self, tmp_path: Path) -> None:
        from torchrl_mbrl._common.serialization import atomic_open

        p = atomic_write(tmp_path / "f.json", "old")
        with pytest.raises(RuntimeError), atomic_open(p) as f:
            f.write("half of the new")
            raise RuntimeError("crash mid-write")
        assert p.read_text() == "old"
        assert [q.name for q in tmp_path.iterdir()] == ["f.json"]

    def test_file_size_limit_efbig_keeps_previous_checkpoint(self, tmp_path: Path) -> None:
        # A real failing write: RLIMIT_FSIZE makes the kernel refuse bytes past the limit
        # (EFBIG), as a full disk refuses them with ENOSPC.
        script = textwrap.dedent(
            f"""
            import errno, resource, signal, sys, torch
            sys.path.insert(0, {str(Path(__file__).resolve().parents[2])!r})
            from torchrl_mbrl._common.serialization import save_checkpoint
            path = {str(tmp_path / "ck.pt")!r}
            save_checkpoint({{"w": torch.zeros(10)}}, path, kind="pets")
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
            try:
                save_checkpoint({{"w": torch.ones(100000)}}, path, kind="pets")
            except OSError as err:
                print("errno", errno.errorcode[err.errno])
            """
        )
        out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                             check=True, timeout=120).stdout
        assert "errno EFBIG" in out
        state = load_checkpoint(tmp_path / "ck.pt", kind="pets")
        assert torch.equal(state["w"], torch.zeros(10))
        assert [q.name for q in tmp_path.iterdir()] == ["ck.pt"]

    def test_check_writable_names_the_directory(self, tmp_path: Path) -> None:
        check_writable(tmp_path)
        with pytest.raises(OSError, match=r"run directory .*gone.* is not writable"):
            check_writable(tmp_path / "gone")


class TestCheckpoints:
    def test_round_trip_kind_and_version(self, tmp_path: Path) -> None:
        from importlib.metadata import version

        w = torch.tensor([[0.1, -2.5, 3e-8], [1e30, -0.0, 7.25]], dtype=torch.float64)
        saved = {"w": w, "i": torch.arange(3), "cfg": {"a": [1, 2.5, None]}}
        path = save_checkpoint(saved, tmp_path / "x.pt", kind="pilco")
        assert path == tmp_path / "x.pt"
        assert set(saved) == {"w", "i", "cfg"}  # the caller's dict gets no header
        state = load_checkpoint(path, kind="pilco")
        assert state["w"].dtype == torch.float64 and state["w"].shape == (2, 3)
        assert torch.equal(state["w"], w) and state["w"][1, 1].signbit()  # bit for bit
        assert state["i"].dtype == torch.int64 and state["i"].tolist() == [0, 1, 2]
        assert state["cfg"] == {"a": [1, 2.5, None]}
        assert checkpoint_version(state) == version("torchrl-mbrl")
        assert checkpoint_version({"w": w}) is None  # a state without the header
        # the kind travels with the file: another algorithm's loader is refused
        with pytest.raises(CheckpointError, match=r"is a pilco file .*not a pets file"):
            load_checkpoint(path, kind="pets")

    def test_unsafe_state_refused_before_writing(self, tmp_path: Path) -> None:
        with pytest.raises(TypeError, match="store arrays as tensors"):
            save_checkpoint({"a": np.zeros(3)}, tmp_path / "x.pt", kind="pilco")
        assert not (tmp_path / "x.pt").exists()

    def test_headerless_file_read_by_its_config_algo(self, tmp_path: Path) -> None:
        torch.save({"config": {"algo": "pets"}, "w": torch.zeros(2)}, tmp_path / "old.pt")
        assert load_checkpoint(tmp_path / "old.pt", kind="pets")["w"].shape == (2,)
        with pytest.raises(CheckpointError, match=r"is a pets file .*use PETS\.load"):
            load_checkpoint(tmp_path / "old.pt", kind="pilco")
        torch.save({"w": torch.zeros(2)}, tmp_path / "foreign.pt")
        with pytest.raises(CheckpointError, match="not a torchrl_mbrl checkpoint"):
            load_checkpoint(tmp_path / "foreign.pt", kind="pets")

    def test_damaged_entry_named(self, tmp_path: Path) -> None:
        path = save_checkpoint({"w": torch.zeros(4096)}, tmp_path / "x.pt", kind="pets")
        data = bytearray(path.read_bytes())
        i = data.find(b"\x00" * 64, 1024)  # inside the tensor's storage entry
        data[i : i + 8] = b"\xff" * 8
        path.write_bytes(bytes(data))
        try:
            load_checkpoint(path, kind="pets")
        except CheckpointError as err:
            assert "damaged" in str(err) and "truncated or corrupt" in str(err)
        else:  # torch does not check CRCs of storages: the values changed silently
            pytest.fail("a damaged checkpoint loaded without an error")

    def test_missing_file(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError):
            load_checkpoint(tmp_path / "none.pt", kind="pets")


# --- plain data (torchrl_mbrl._common.plain): one conversion, five former copies --------------
# Verbatim copies of the converters that to_plain / from_plain replace; each mode must give
# exactly what its former copy gave.
def _old_config_plain(value):  # torchrl_mbrl/_common/config.py `_plain`
    from collections.abc import Mapping

    if isinstance(value, tuple):
        return [_old_config_plain(v) for v in value]
    if isinstance(value, list):
        return [_old_config_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _old_config_plain(v) for k, v in value.items()}
    return value


def _old_jsonable(value):  # torchrl_mbrl/runs/run_dir.py `_jsonable`
    import math
    from collections.abc import Mapping

    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (list, tuple)):
        return [_old_jsonable(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _old_jsonable(v) for k, v in value.items()}
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def _old_mbpo_plain(value, where):  # sb3_mbrl/mbpo.py `_plain`
    from collections.abc import Mapping

    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, torch.dtype):
        return {"__torch_dtype__": str(value).removeprefix("torch.")}
    if isinstance(value, (list, tuple)):
        return [_old_mbpo_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping) and all(isinstance(k, str) for k in value):
        return {k: _old_mbpo_plain(v, f"{where}[{k!r}]") for k, v in value.items()}
    raise TypeError(
        f"{where} is a {type(value).__name__}, not plain data: the dynamics model's "
        "constructor arguments cannot be stored safely"
    )


def _old_mbpo_unplain(value):  # sb3_mbrl/mbpo.py `_unplain`
    if isinstance(value, dict):
        if set(value) == {"__torch_dtype__"}:
            dtype = getattr(torch, str(value["__torch_dtype__"]), None)
            if not isinstance(dtype, torch.dtype):
                raise ValueError(f"unknown torch dtype {value['__torch_dtype__']!r}")
            return dtype
        return {k: _old_mbpo_unplain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_old_mbpo_unplain(v) for v in value]
    return value


def _old_py(value):  # sb3_mbrl/mbpo.py `_py`
    if isinstance(value, (tuple, list)):
        return [_old_py(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _old_tuples(value):  # sb3_mbrl/mbpo.py `_tuples`
    return tuple(_old_tuples(v) for v in value) if isinstance(value, list) else value


def _old_pilco_plain(value):  # torchrl_mbrl/pilco/trainer.py `_plain`
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _old_pilco_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_old_pilco_plain(v) for v in value)
    return value


def _same(a, b) -> bool:
    """Equal values of equal types, tensors by dtype and content, recursively."""
    if type(a) is not type(b):
        return False
    if isinstance(a, torch.Tensor):
        return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and a != a:
        return b != b
    return a == b


class TestPlain:
    @staticmethod
    def _config_values():
        from types import MappingProxyType

        return [
            None, 3, 2.5, "s", True, (1, (2, 3)), [1, [2, (3,)]], {"a": (1, 2), 3: {"b": []}},
            MappingProxyType({"x": (1,)}), np.float32(1.5), {"k": {1, 2}}, (),
        ]

    def test_keep_is_the_config_conversion(self) -> None:
        from torchrl_mbrl._common.plain import to_plain

        for v in self._config_values():
            assert _same(to_plain(v), _old_config_plain(v)), v

    def test_json_is_the_run_dir_conversion(self) -> None:
        from torchrl_mbrl._common.plain import to_plain

        values = [
            *self._config_values(), float("nan"), float("-inf"), np.float64("inf"),
            np.int64(7), np.bool_(True), np.array(2.0), np.array([1.0, 2.0]), torch.tensor(3),
            torch.tensor([1, 2]), {"row": {"nll": np.float32("nan"), 1: (np.int32(2), "x")}},
            Path("/tmp/x"), object,
        ]
        for v in values:
            assert _same(to_plain(v, leaves="json"), _old_jsonable(v)), v

    def test_strict_is_mbpos_kwargs_conversion(self) -> None:
        from torchrl_mbrl._common.plain import to_plain

        why = "the dynamics model's constructor arguments cannot be stored safely"
        good = [
            None, 1, 1.5, "s", True, np.float64(2.0), torch.float32, torch.bfloat16,
            {"hidden_sizes": (200, 200), "dtype": torch.float64, "opt": {"lr": 1e-3}},
            [(1, 2), {"a": None}],
        ]
        for v in good:
            new = to_plain(v, leaves="strict", where="ensemble_kwargs", why=why)
            assert _same(new, _old_mbpo_plain(v, "ensemble_kwargs")), v
        bad = [np.int64(1), np.zeros(2), {1: 2}, {"act": torch.nn.ReLU}, [1, {"x": object()}],
               {"sizes": (1, np.float32(2))}]
        for v in bad:
            with pytest.raises(TypeError) as old:
                _old_mbpo_plain(v, "ensemble_kwargs")
            with pytest.raises(TypeError) as new:
                to_plain(v, leaves="strict", where="ensemble_kwargs", why=why)
            assert str(new.value) == str(old.value), v

    def test_from_plain_is_mbpos_unplain(self) -> None:
        from torchrl_mbrl._common.plain import from_plain

        for v in [None, 1, [1, [2]], {"a": {"__torch_dtype__": "float16"}, "b": [1, {"c": 2}]},
                  {"__torch_dtype__": "int64", "x": 1}, {"__torch_dtype__": "float32"}]:
            assert _same(from_plain(v), _old_mbpo_unplain(v)), v
        for v in [{"__torch_dtype__": "nonsense"}, {"__torch_dtype__": "nn"}]:
            with pytest.raises(ValueError) as old:
                _old_mbpo_unplain(v)
            with pytest.raises(ValueError) as new:
                from_plain(v)
            assert str(new.value) == str(old.value)

    def test_python_and_tuples_are_mbpos_rng_state_conversion(self) -> None:
        import json
        import random

        from torchrl_mbrl._common.plain import from_plain, to_plain

        random.seed(3)
        np_state = np.random.RandomState(5).get_state()
        values = [random.getstate(), list(np_state[2:]), (np.int64(1), [np.float32(0.5), None]),
                  3, "MT19937"]
        for v in values:
            plain = to_plain(v, leaves="python")
            assert _same(plain, _old_py(v)), v
            back = json.loads(json.dumps(plain))
            assert _same(from_plain(back, sequences="tuple"), _old_tuples(back))
        assert from_plain(json.loads(json.dumps(to_plain(random.getstate(), leaves="python"))),
                          sequences="tuple") == random.getstate()

    def test_torch_is_pilcos_checkpoint_conversion(self) -> None:
        from torchrl_mbrl._common.plain import to_plain

        values = [
            np.arange(6.0).reshape(2, 3).T,  # non-contiguous
            [np.zeros(2, np.float32), np.ones((1, 2))],
            (np.int64(3), np.float32(0.25), True, None, "x"),
            [{"trial": np.int64(0), "return": np.float64(-1.5), "success": np.bool_(False)}],
            {1: np.zeros(1), "k": (2, [3])}, torch.ones(2), 4,
        ]
        for v in values:
            assert _same(to_plain(v, leaves="torch", sequences="keep"), _old_pilco_plain(v)), v

    def test_bad_options_are_refused(self) -> None:
        from torchrl_mbrl._common.plain import from_plain, to_plain

        with pytest.raises(ValueError, match="leaves must be one of"):
            to_plain(1, leaves="yaml")
        with pytest.raises(ValueError, match="sequences must be"):
            to_plain(1, sequences="tuple")
        with pytest.raises(ValueError, match="sequences must be"):
            from_plain(1, sequences="keep")
