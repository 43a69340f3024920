"""How a result was computed: the code's commit and the machine's side of the method.

Two rows of ``metrics.csv`` may come from different hosts: ``train.kernels=auto`` picks the
fused or the plain kernels, and bfloat16 or float32 MLPs, per host. Every run records which
(``metrics.json``: ``compute`` and ``git_commit``), and a checkpoint is resumed only under the
same.
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent


def process_age_seconds() -> float | None:
    """Wall seconds since this process started (Linux: ``/proc/self/stat``'s start time against
    ``/proc/uptime``), so that a job's imports count in its overhead; None elsewhere."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22 of stat(5), seconds after boot
        return max(float(Path("/proc/uptime").read_text().split()[0]) - started, 0.0)
    except (OSError, ValueError, IndexError):
        return None


@functools.cache
def git_commit() -> str:
    """The checkout's commit, with ``-dirty`` if tracked files differ from it; ``unknown``
    outside a git checkout."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=30,
                              check=True).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("-dirty" if dirty else "")


def first_processor(cpuinfo: str) -> dict[str, str]:
    """The fields of the first processor's block of a ``/proc/cpuinfo`` text.

    >>> first_processor("processor: 0\\nmodel name: A\\n\\nprocessor: 1\\nmodel name: B")["model name"]
    'A'
    """
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            if fields:
                break  # the first processor's block ends
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


@functools.cache
def cpu_model() -> str:
    try:
        name = first_processor(Path("/proc/cpuinfo").read_text()).get("model name")
    except OSError:
        name = None
    return name or platform.processor() or platform.machine()


# the vector features the fused kernels choose between (csrc/; docs/performance.md), in the
# order a description lists them
KERNEL_FEATURES = ("avx2", "fma", "avx512f", "amx_bf16")


def describe_cpu(cpuinfo: str) -> str:
    """The first processor of a ``/proc/cpuinfo`` text: its model name, family, model and
    stepping (a name such as "AMD EPYC" covers several generations), and which of the kernels'
    vector features it has. A text without ``flags`` gives the name alone (maybe "").

    >>> describe_cpu("vendor_id: AuthenticAMD\\ncpu family: 23\\nmodel: 49\\nmodel name: AMD EPYC\\n"
    ...              "stepping: 0\\nflags: fpu avx avx2 fma\\n\\nprocessor: 1\\nmodel name: other")
    'AMD EPYC (family 23 model 49 stepping 0; avx2 fma, no avx512f amx_bf16)'
    """
    fields = first_processor(cpuinfo)
    name = fields.get("model name", "")
    if "flags" not in fields:
        return name
    flags = set(fields["flags"].split())
    has = [f for f in KERNEL_FEATURES if f in flags]
    lacks = [f for f in KERNEL_FEATURES if f not in flags]
    identity = " ".join(f"{label} {fields[key]}" for label, key in
                        (("family", "cpu family"), ("model", "model"), ("stepping", "stepping")) if key in fields)
    features = ", ".join(part for part in (" ".join(has), "no " + " ".join(lacks) if lacks else "") if part)
    details = "; ".join(part for part in (identity, features) if part)
    return f"{name} ({details})".strip()


@functools.cache
def cpu_identity() -> str:
    """:func:`describe_cpu` of this machine (the bench's ``machine``); :func:`cpu_model` where
    ``/proc/cpuinfo`` cannot be read."""
    try:
        return describe_cpu(Path("/proc/cpuinfo").read_text()) or cpu_model()
    except OSError:
        return cpu_model()


def set_threads(threads: int) -> int:
    """Use ``threads`` CPU threads for torch, its OpenMP pool and the fused kernels (0: torch's
    default, every core); returns the count in force."""
    if threads < 0:
        raise ValueError(f"threads must be 0 (every core) or more, got {threads}")
    if threads > 0:
        torch.set_num_threads(threads)  # also sets OpenMP's count, which the C++ kernels use
    return torch.get_num_threads()


def compute_record(device: torch.device, fused: bool, mlp_dtype: torch.dtype) -> dict[str, object]:
    """docs/interface.md's ``compute``: where and how a run's numbers were computed."""
    return {"device": str(device), "kernels": "fused" if fused else "reference",
            "mlp_dtype": str(mlp_dtype).removeprefix("torch."), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "cpu": cpu_model()}
