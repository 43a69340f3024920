"""Imported first by every stage's ``python -m`` shim: no garbage collection while the stage's
modules load. They make about a million objects that live to the end, and each of the collector's
full passes walks them all: 0.3 s of a training job's start and 0.6 s of its exit went there.
:func:`objnerf.cli.stage_main` turns collection back on once the imports are done, with their
objects kept out of every later pass (``gc.freeze``), the one at exit included. A stage called
from Python without this module leaves the collector as it was."""

import gc

held = gc.isenabled()  # whether collection is held off here, for objnerf.cli to give back
gc.disable()
