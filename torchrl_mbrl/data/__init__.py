"""Training data of the model-based algorithms: the model-branch pool and its real/model mixing."""

from __future__ import annotations

from torchrl_mbrl.data.pool import ModelPool, obs_shape, real_batch_size

__all__ = ["ModelPool", "obs_shape", "real_batch_size"]
