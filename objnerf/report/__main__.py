"""``python -m objnerf.report step=aggregate|figures|user ...``: the study's tables and figures (:mod:`objnerf.report.stage`)."""

import objnerf.startup  # noqa: F401  (first: see its docstring)
from objnerf.report.stage import main

if __name__ == "__main__":
    main()
