# objnerf: `make reproduce` runs the study, `make test` runs the tests. Both build .venv from
# environment.lock first when it is missing or the lock (or pyproject.toml) changed since.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.objnerf-installed
CORES ?= all

.PHONY: env reproduce test test-fast bench bench-spread bench-gpu slurm slurm-down clean-results

env: $(STAMP)

$(STAMP): environment.lock pyproject.toml
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip==26.3
	# --no-deps: the lock is complete, and nothing it names may pull another torch build.
	$(BIN)/python -m pip install --quiet --no-deps -r environment.lock
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python -c "import torch, bpy, pycolmap, snakemake, hydra, cv2, OpenEXR, skimage.measure, trimesh, fast_simplification, xdist; print('environment ok: torch', torch.__version__)"
	$(BIN)/python -m objnerf.kernels   # compile the fused CPU kernels once (a few minutes)
	touch $@

reproduce: $(STAMP)
	$(BIN)/snakemake --cores $(CORES) reproduce_all
	$(BIN)/snakemake --report results/report.html

# two workers, one test file each at a time (a file's fixtures are made once): most tests wait on
# a one-thread subprocess or on SLURM, so two at once fill the cores
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

# the fast tier (under 3 minutes): no test marked slow, none that renders with Blender
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not slow and not blender"

bench: $(STAMP)
	$(BIN)/python -m objnerf.bench out=results/bench.json

# a one-node SLURM cluster on this machine (Debian's slurmctld, slurmd, munge; needs root), for tests/test_slurm.py
slurm:
	bash workflow/slurm/local-cluster.sh up

slurm-down:
	bash workflow/slurm/local-cluster.sh down

# the plain PyTorch path on a CUDA GPU against the CPU on the same machine (one line and exit 0 without a GPU)
bench-gpu: $(STAMP)
	$(BIN)/python -m objnerf.bench_gpu results/bench-gpu.json

# the bench BENCH_RUNS times in a row, then their median and spread beside the performance targets
BENCH_RUNS ?= 3
bench-spread: $(STAMP)
	for i in $$(seq $(BENCH_RUNS)); do $(BIN)/python -m objnerf.bench out=results/bench-$$i.json || exit 1; done
	set -o pipefail; $(BIN)/python -m objnerf.bench_spread $$(seq -f 'results/bench-%g.json' $(BENCH_RUNS)) | tee results/bench-spread.md

clean-results:
	rm -rf results/* .snakemake
