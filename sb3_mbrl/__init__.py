"""sb3_mbrl: MBPO as a drop-in stable-baselines3 SAC."""

__all__: list[str] = []
