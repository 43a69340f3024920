# The same pinned environment as `make env`, for `snakemake --sdm conda` on machines without
# the project's .venv (a cluster node, say). By default the rules run with the Python that
# runs Snakemake, i.e. .venv.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -r ../../environment.lock
