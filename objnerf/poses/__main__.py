"""``python -m objnerf.poses``: the poses training starts from (:mod:`objnerf.poses.stage`)."""

import objnerf.startup  # noqa: F401  (first: see its docstring)
from objnerf.poses.stage import main

if __name__ == "__main__":
    main()
