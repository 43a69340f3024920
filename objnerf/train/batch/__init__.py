"""Several training runs in one process: :mod:`objnerf.train.batch.stage`."""
