"""``python tools/job_args.py PROFILE SPLIT RUN``: the overrides a workflow training job passes
to ``python -m objnerf.train`` (``objnerf/workflow.py``, ``train_args``), one thread, to time or
debug one job by hand outside Snakemake, e.g.::

    python -m objnerf.train data=results/datasets/single-cup-r1.1/poses_ideal__masks_ideal \\
        out_dir=/tmp/run $(python tools/job_args.py study test cup_v100_d1_x0_s0)

RUN is a run folder's name (``OBJECT_vVIEWS_dDEPTH_xEXTRINSICS_sSEED[_robust]``).
"""

import sys

from objnerf import workflow

if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    try:
        profile, _ = workflow.load_profile(sys.argv[1])
        print(" ".join(workflow.train_args(sys.argv[2], sys.argv[3], profile, threads=1)))
    except ValueError as err:
        sys.exit(f"job_args: {err}")
