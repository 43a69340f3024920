"""``python -m objnerf.masks``: the instance masks training sees (:mod:`objnerf.masks.stage`)."""

from objnerf.masks.stage import main

if __name__ == "__main__":
    main()
