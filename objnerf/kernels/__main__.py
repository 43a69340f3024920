"""``python -m objnerf.kernels``: compile the fused CPU kernels now (``make`` does this once)."""

import os

os.environ.setdefault("MAX_JOBS", "2")

from objnerf.kernels import build  # noqa: E402  (MAX_JOBS must be set before the build reads it)

build()
