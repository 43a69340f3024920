"""Imported first by every stage's ``python -m`` shim: no garbage collection while the stage's
modules load. They make about a million objects that live to the end, and each of the collector's
full passes walks them all: 0.3 s of a training job's start and 0.6 s of its exit went there.
:func:`objnerf.cli.stage_main` turns collection back on once the imports are done, with their
objects kept out of every later pass (``gc.freeze``), the one at exit included."""

import gc

gc.disable()
