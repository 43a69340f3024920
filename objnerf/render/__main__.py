"""``python -m objnerf.render``: render a procedural tabletop scene into a dataset folder (:mod:`objnerf.render.stage`)."""

import objnerf.startup  # noqa: F401  (first: see its docstring)
from objnerf.render.stage import main

if __name__ == "__main__":
    main()
