"""``python -m objnerf.train``: train one object's NeRF and evaluate it (:mod:`objnerf.train.stage`)."""

import objnerf.startup  # noqa: F401  (first: see its docstring)
from objnerf.train.stage import main

if __name__ == "__main__":
    main()
