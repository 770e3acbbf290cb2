"""Task.obs_preprocess: angle dims to sin/cos, excluded dims dropped, any batch shape."""

from __future__ import annotations

import torch

from torchrl_mbrl.envs import Task, get_task


def _task(**kwargs) -> Task:
    return Task("test/Preprocess-v0", obs_dim=4, action_dim=1, reward_fn=lambda o, a, n: n[..., 0],
                **kwargs)


class TestObsPreprocess:
    def test_angles_become_sin_cos(self, device: torch.device) -> None:
        task = _task(angle_dims=(2,))
        obs = torch.tensor([[1.0, 2.0, torch.pi / 2, 4.0]], device=device)
        out = task.obs_preprocess(obs)
        assert out.shape == (1, task.preprocessed_obs_dim) == (1, 5)
        torch.testing.assert_close(out, torch.tensor([[1.0, 2.0, 4.0, 1.0, 0.0]], device=device))

    def test_excluded_dims_are_dropped(self) -> None:
        task = _task(angle_dims=(1,), model_input_exclude_dims=(0,))
        obs = torch.arange(24.0).reshape(2, 3, 4)
        out = task.obs_preprocess(obs)
        assert out.shape == (2, 3, task.preprocessed_obs_dim) == (2, 3, 4)
        torch.testing.assert_close(out[..., :2], obs[..., 2:])
        torch.testing.assert_close(out[..., 2], torch.sin(obs[..., 1]))
        torch.testing.assert_close(out[..., 3], torch.cos(obs[..., 1]))

    def test_no_preprocessing_is_identity(self) -> None:
        obs = torch.randn(5, 4, dtype=torch.float64)
        assert _task().obs_preprocess(obs) is obs

    def test_position_free_model_inputs_for_locomotion(self) -> None:
        for env_id in ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5"):
            task = get_task(env_id)
            obs = torch.zeros(3, task.obs_dim)
            shifted = obs.clone()
            shifted[:, 0] = 123.0  # the root x: rewards need it, dynamics do not
            torch.testing.assert_close(task.obs_preprocess(obs), task.obs_preprocess(shifted))
