"""``python -m objnerf.ingest``: a user's capture as a dataset folder (docs/interface.md) (:mod:`objnerf.ingest.stage`)."""

from objnerf.ingest.stage import main

if __name__ == "__main__":
    main()
