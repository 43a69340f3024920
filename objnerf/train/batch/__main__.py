"""``python -m objnerf.train.batch``: several training runs in one process (:mod:`objnerf.train.batch.stage`)."""

import objnerf.startup  # noqa: F401  (first: see its docstring)
from objnerf.train.batch.stage import main

if __name__ == "__main__":
    main()
