"""``python -m objnerf.report step=aggregate|figures|user ...``: the study's tables and figures (:mod:`objnerf.report.stage`)."""

from objnerf.report.stage import main

if __name__ == "__main__":
    main()
