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
            sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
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
