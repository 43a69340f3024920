"""This checkout's build of the fused kernels against another build of them (an older commit's
``objnerf_fused.so``), in alternating processes (docs/performance.md, eighteenth round).

``python tools/build_ab.py late DATASET STATE OTHER_SO THREADS ROUNDS``: ROUNDS rounds, each of
two processes, one a build (the order flipped every other round). Each loads the trainer state
STATE of the cup (``tools/profile_step.py DATASET cup 2000 STATE`` saves one), takes 10 steps,
then times 40: every process takes the same steps (the same rays and samples), so that only the
kernels differ. Prints each build's median milliseconds a step and the median difference within
a round.

``python tools/build_ab.py backward DATASET STATE OTHER_SO THREADS ROUNDS``: as ``late``, but
times the encoding's backward with the tables' Adam step alone (``backward_adam``), 30 calls on
the inputs of the 11th step's call, each on fresh copies of the tables and moments.

``python tools/build_ab.py mlp DATASET STATE OTHER_SO THREADS ROUNDS``: as ``backward``, for the
float32 MLPs' backward (``mlp_backward_f32``): each of the 11th step's calls (the colour MLP's and
the density MLP's) 30 times; the milliseconds of all of them, and their outputs compared.
``mlp_forward``: the same for the colour MLP's forward that keeps its hidden layers
(``mlp_forward_f32_keeping``).

``python tools/build_ab.py schedule DATASET OTHER_SO ROUNDS``: the same with whole runs of the
cup's default schedule from the start (the seconds of its steps), and whether every run's field
ends bit for bit the same.

OTHER_SO is a build folder's ``objnerf_fused.so`` (``build/torch_extensions/KEY/``): build the
older sources once (``git worktree add /tmp/old COMMIT``, then its ``python -m
objnerf.train.fused``) and copy the file out; both builds run this checkout's Python code. A
build from before the eighteenth round is given that round's new functions, doing what it did
(:class:`BeforeKeptHidden`), and one from before the nineteenth round the input gradient of all
columns (:class:`BeforeInputGradColumns`). Two builds cannot share a process: Python hands back the module it
loaded first for the second file of the same name.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

THIS_BUILD = "-"
# the modes that time one extension call of a late step, and that call
CALLS = {"backward": "backward_adam", "mlp": "mlp_backward_f32", "mlp_forward": "mlp_forward_f32_keeping"}
LATE_MODES = ("late", *CALLS)


def first_columns(result: list, input_grad_columns: int) -> list:
    """``mlp_backward_f32``'s result as a build that takes ``input_grad_columns`` gives it: the
    input gradient's first columns only."""
    grad_x, *grad_weights = result
    if grad_x is not None and input_grad_columns != -1:
        grad_x = grad_x[:, :input_grad_columns]
    return [grad_x, *grad_weights]


class BeforeKeptHidden:
    """A build from before the float32 MLP kept its hidden layers (eighteenth round), with that
    round's calls: the forward keeps nothing and the backward computes them again, as it did."""

    def __init__(self, module):
        self.module = module

    def __getattr__(self, name):
        return getattr(self.module, name)

    def mlp_forward_f32_keeping(self, x, weights, kernel):
        return [self.module.mlp_forward_f32(x, weights, kernel)]

    def mlp_backward_f32(self, x, weights, grad_out, want_input_grad, kernel, kept=(), input_grad_columns=-1):
        return first_columns(self.module.mlp_backward_f32(x, weights, grad_out, want_input_grad, kernel),
                             input_grad_columns)


class BeforeInputGradColumns:
    """A build from before the float32 MLP's backward could give its input's first columns only
    (nineteenth round): it computes them all, as it did, and hands back the first ones."""

    def __init__(self, module):
        self.module = module

    def __getattr__(self, name):
        return getattr(self.module, name)

    def mlp_backward_f32(self, x, weights, grad_out, want_input_grad, kernel, kept=(), input_grad_columns=-1):
        return first_columns(self.module.mlp_backward_f32(x, weights, grad_out, want_input_grad, kernel, kept),
                             input_grad_columns)


def use_build(path: str) -> None:
    """Make ``fused.extension()`` the module in ``path`` (before anything loaded this checkout's)."""
    from objnerf.train import fused

    loader = importlib.machinery.ExtensionFileLoader("objnerf_fused", path)
    spec = importlib.util.spec_from_file_location("objnerf_fused", path, loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    if not hasattr(module, "mlp_forward_f32_keeping"):
        module = BeforeKeptHidden(module)
    elif "input_grad_columns" not in module.mlp_backward_f32.__doc__:
        module = BeforeInputGradColumns(module)
    fused.extension = lambda: module


def worker(mode: str, build: str, args: list[str]) -> dict:
    """One process's measurement (module docstring), as a dict for the parent."""
    import torch

    from objnerf import provenance
    from objnerf.cli import compose
    from objnerf.train.trainer import Trainer, prepare

    if build != THIS_BUILD:
        use_build(build)
    if mode in LATE_MODES:
        provenance.set_threads(int(args[2]))
    cfg = compose("train", [f"data={args[0]}", "object=cup", "out_dir=/nonexistent"])
    run = Trainer(cfg, prepare(cfg), torch.device("cpu"))
    if mode in LATE_MODES:
        run.load(torch.load(args[1], weights_only=False))
        for _ in range(10):
            run.train_step()
    if mode in CALLS:
        return time_calls(run, CALLS[mode])
    steps = 40 if mode == "late" else cfg.train.steps
    start = time.perf_counter()
    for _ in range(steps):
        run.train_step()
    seconds = time.perf_counter() - start
    digest = hashlib.sha256(b"".join(t.numpy().tobytes() for t in run.field.state_dict().values())).hexdigest()
    return {"ms_a_step": 1000 * seconds / steps, "seconds": seconds, "field": digest}


def time_calls(run, name: str) -> dict:
    """Median milliseconds of the next step's calls of the extension's ``name``, all of them 30
    times, each on fresh copies of its tensors (``backward_adam`` steps the tables and moments in
    place); the digest of the last repetition's tensors and outputs (worker, the modes of
    ``CALLS``)."""
    import torch

    from objnerf.train import fused

    module, recorded = fused.extension(), []

    class Recording:
        def __getattr__(self, attribute):
            return getattr(module, attribute)

    def record(*args):
        recorded.append([a.clone() if isinstance(a, torch.Tensor) else a for a in args])
        return getattr(module, name)(*args)

    recording = Recording()
    setattr(recording, name, record)
    fused.extension = lambda: recording
    run.train_step()
    fused.extension = lambda: module
    if not recorded:
        sys.exit(f"build_ab: the step made no {name} call")
    times = []
    for _ in range(30):
        fresh = [[a.clone() if isinstance(a, torch.Tensor) else a for a in args] for args in recorded]
        start = time.perf_counter()
        outputs = [getattr(module, name)(*args) for args in fresh]
        times.append(time.perf_counter() - start)
    tensors = [a for args in fresh for a in args if isinstance(a, torch.Tensor)]
    for out in outputs:
        tensors += [t for t in (out if isinstance(out, (list, tuple)) else [out]) if isinstance(t, torch.Tensor)]
    digest = hashlib.sha256(b"".join(t.contiguous().numpy().tobytes() for t in tensors)).hexdigest()
    return {"ms_a_step": 1000 * statistics.median(times), "seconds": sum(times), "field": digest}


def compare(mode: str, other_so: str, rounds: int, args: list[str]) -> None:
    labels = {THIS_BUILD: "this build", other_so: "the other build"}
    results: dict[str, list[dict]] = {build: [] for build in labels}
    for r in range(rounds):
        for build in (THIS_BUILD, other_so) if r % 2 == 0 else (other_so, THIS_BUILD):
            out = subprocess.run([sys.executable, __file__, "worker", mode, build, *args], capture_output=True, text=True)
            if out.returncode:
                sys.exit(f"build_ab: a {labels[build]} process failed:\n{out.stderr[-2000:]}")
            results[build].append(json.loads(out.stdout.strip().splitlines()[-1]))
    key = "seconds" if mode == "schedule" else "ms_a_step"
    unit = {"late": "ms a step", "backward": "ms a call", "schedule": "s for the schedule"}.get(mode,
                                                                                            "ms for the calls")
    for build, label in labels.items():
        values = [r[key] for r in results[build]]
        print(f"{label}: {statistics.median(values):.2f} {unit} (each process: {' '.join(f'{v:.2f}' for v in values)})")
    paired = [a[key] - b[key] for a, b in zip(results[THIS_BUILD], results[other_so])]
    print(f"this build minus the other, round by round: median {statistics.median(paired):+.2f} "
          f"({sum(d < 0 for d in paired)} of {len(paired)} rounds faster)")
    fields = {r["field"] for rs in results.values() for r in rs}
    what = {"late": "field", "schedule": "field",
            "backward": "tables and moments after the call"}.get(mode, "outputs of the calls")
    print(f"every process's {what} bit for bit the same:", len(fields) == 1)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    if len(sys.argv) >= 4 and sys.argv[1] == "worker":
        print(json.dumps(worker(sys.argv[2], sys.argv[3], sys.argv[4:])))
    elif len(sys.argv) == 7 and sys.argv[1] in LATE_MODES:
        compare(sys.argv[1], sys.argv[4], int(sys.argv[6]), [sys.argv[2], sys.argv[3], sys.argv[5]])
    elif len(sys.argv) == 5 and sys.argv[1] == "schedule":
        compare("schedule", sys.argv[3], int(sys.argv[4]), [sys.argv[2]])
    else:
        sys.exit(__doc__)
