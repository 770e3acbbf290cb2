"""The planner's precision follows the hardware: bf16 only where its matmuls are native."""

from __future__ import annotations

import json

import pytest
import torch

from torchrl_mbrl.planners import config as planner_config
from torchrl_mbrl.planners.config import PlannerConfig, native_bf16

AVX2 = "processor : 0\nflags : fpu sse2 avx avx2 fma\n"
AVX512_BF16 = "processor : 0\nflags : fpu avx2 avx512f avx512bw avx512_bf16\n"
AMX = "processor : 0\nflags : fpu avx2 amx_tile amx_bf16\n"


class TestNativeBf16:
    @pytest.mark.parametrize(("text", "native"), [(AVX2, False), (AVX512_BF16, True),
                                                   (AMX, True), ("", False)])  # fmt: skip
    def test_cpu_flags(self, text: str, native: bool) -> None:
        assert native_bf16("cpu", cpuinfo=text) is native

    def test_this_machine_reads_proc_cpuinfo(self) -> None:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
        assert native_bf16("cpu") is ("avx512_bf16" in flags or "amx_bf16" in flags)


class TestResolvedPrecision:
    @pytest.mark.parametrize("native", [False, True])
    def test_auto_follows_the_device(self, monkeypatch, native: bool) -> None:
        monkeypatch.setattr(planner_config, "native_bf16", lambda device: native)
        cfg = PlannerConfig(precision="auto")
        assert cfg.resolved_precision() == ("bf16" if native else "fp32")
        dtype = cfg.planner_kwargs()["autocast_dtype"]
        assert dtype == (torch.bfloat16 if native else None)

    def test_explicit_choices_and_the_older_flag(self, monkeypatch) -> None:
        monkeypatch.setattr(planner_config, "native_bf16", lambda device: True)
        assert PlannerConfig().resolved_precision() == "fp32"  # the default stays fp32
        assert PlannerConfig(precision="bf16").resolved_precision() == "bf16"
        assert PlannerConfig(bf16=True).planner_kwargs()["autocast_dtype"] == torch.bfloat16
        assert "precision" not in PlannerConfig().planner_kwargs()


class TestPETSRecordsTheChoice:
    @pytest.mark.parametrize("native", [False, True])
    def test_config_json_says_what_auto_chose(self, tmp_path, monkeypatch, native) -> None:
        from torchrl_mbrl.pets import PETS, loop

        monkeypatch.setattr(planner_config, "native_bf16", lambda device: native)
        monkeypatch.setattr(loop, "native_bf16", lambda device: native)
        agent = PETS("Pendulum-v1", seed=0, out_dir=tmp_path, precision="auto",
                     num_candidates=8, top_k=2, num_particles=2, planning_horizon=3)  # fmt: skip
        chosen = "bf16" if native else "fp32"
        assert agent.config.planner.precision == chosen
        assert agent.planner.autocast_dtype == (torch.bfloat16 if native else None)
        saved = json.loads((tmp_path / "config.json").read_text())
        assert saved["planner"]["precision"] == chosen

    def test_emulated_bf16_is_said(self, monkeypatch, caplog) -> None:
        from torchrl_mbrl.pets import PETS, loop

        monkeypatch.setattr(loop, "native_bf16", lambda device: False)
        with caplog.at_level("WARNING", logger="torchrl_mbrl.pets.loop"):
            PETS("Pendulum-v1", seed=0, precision="bf16", num_candidates=8, top_k=2,
                 num_particles=2, planning_horizon=3)  # fmt: skip
        assert "emulated" in caplog.text
