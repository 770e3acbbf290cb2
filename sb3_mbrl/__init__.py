"""sb3_mbrl: MBPO as a drop-in stable-baselines3 SAC."""

from sb3_mbrl.buffers import MixedReplayBuffer, ModelPool
from sb3_mbrl.critic_value import SACStateValue
from sb3_mbrl.mbpo import MBPO, MBPOConfig, SACOptions

__all__ = ["MBPO", "MBPOConfig", "MixedReplayBuffer", "ModelPool", "SACOptions", "SACStateValue"]
