"""``python -m objnerf.masks``: the instance masks training sees (:mod:`objnerf.masks.stage`)."""

import objnerf.startup  # noqa: F401  (first: see its docstring)
from objnerf.masks.stage import main

if __name__ == "__main__":
    main()
