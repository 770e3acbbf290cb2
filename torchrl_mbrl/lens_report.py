"""Moved to :mod:`torchrl_mbrl.diagnostics.report`; this import path keeps working."""

from torchrl_mbrl.diagnostics.report import *  # noqa: F403
from torchrl_mbrl.diagnostics.report import (
    __all__,  # noqa: F401
    main,
)

if __name__ == "__main__":
    raise SystemExit(main())
