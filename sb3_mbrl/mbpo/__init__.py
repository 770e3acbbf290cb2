"""MBPO (Janner et al., 2019) as a stable-baselines3 ``SAC`` subclass.

:mod:`~sb3_mbrl.mbpo.mbpo` holds the algorithm; its neighbours hold the configuration
(:mod:`~sb3_mbrl.mbpo.config`), the observation layout (:mod:`~sb3_mbrl.mbpo.obs_layout`), the
schedules (:mod:`~sb3_mbrl.mbpo.schedule`), the models and branches
(:mod:`~sb3_mbrl.mbpo.models`), the run's epochs (:mod:`~sb3_mbrl.mbpo.epochs`), the lenses
(:mod:`~sb3_mbrl.mbpo.lenses`), the non-finite guard (:mod:`~sb3_mbrl.mbpo.guard`), persistence
(:mod:`~sb3_mbrl.mbpo.persistence`, :mod:`~sb3_mbrl.mbpo.resume`) and ``mbrl train mbpo``
(:mod:`~sb3_mbrl.mbpo.cli`).
"""

from sb3_mbrl.mbpo.cli import cli_main
from sb3_mbrl.mbpo.config import STREAMS, MBPOConfig, SACOptions, stream_seeds
from sb3_mbrl.mbpo.mbpo import MBPO
from sb3_mbrl.mbpo.obs_layout import ObsLayout

__all__ = ["MBPO", "STREAMS", "MBPOConfig", "ObsLayout", "SACOptions", "cli_main", "stream_seeds"]
