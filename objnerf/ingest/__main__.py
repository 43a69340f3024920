"""``python -m objnerf.ingest``: a user's capture as a dataset folder (docs/interface.md) (:mod:`objnerf.ingest.stage`)."""

import objnerf.startup  # noqa: F401  (first: see its docstring)
from objnerf.ingest.stage import main

if __name__ == "__main__":
    main()
