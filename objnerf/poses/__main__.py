"""``python -m objnerf.poses``: the poses training starts from (:mod:`objnerf.poses.stage`)."""

from objnerf.poses.stage import main

if __name__ == "__main__":
    main()
