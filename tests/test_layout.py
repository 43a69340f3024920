"""The package's shape: floors that imports only go down, no import cycles (function-level imports
included), stage logic in importable modules behind thin ``__main__`` shims, and no source file a
newcomer cannot read in one sitting."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

PACKAGE = REPO / "objnerf"

# Lowest first. A module may import from its own floor or a lower one, never a higher one. The
# longest matching prefix names a module's floor; stage modules and shims are the top floor.
FLOORS = [
    ("objnerf.startup", "objnerf.errors", "objnerf.geometry", "objnerf.config", "objnerf.provenance", "objnerf.kernels"),
    ("objnerf.io", "objnerf.mesh"),
    ("objnerf.dataset",),
    ("objnerf.evaluation.image", "objnerf.evaluation.surface", "objnerf.evaluation.poses"),
    ("objnerf.render", "objnerf.poses", "objnerf.masks", "objnerf.ingest"),
    ("objnerf.train.field", "objnerf.train.volrend"),
    ("objnerf.train.sampling",),
    ("objnerf.train.renderer",),
    ("objnerf.train.engine",),
    ("objnerf.evaluation.extract", "objnerf.evaluation.run"),
    ("objnerf.report",),
    ("objnerf.cli",),
    ("objnerf.workflow", "objnerf.job_resources", "objnerf.export", "objnerf.bench", "objnerf.bench_spread", "objnerf.bench_gpu"),
]
TOP = len(FLOORS)
PACKAGE_ROOTS = ("objnerf", "objnerf.train", "objnerf.evaluation", "objnerf.train.batch")  # namespaces of several floors


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(path: Path, known: dict[str, Path]) -> set[str]:
    """Every objnerf module ``path`` imports anywhere in it (module level, in functions, under
    TYPE_CHECKING); ``from package import name`` counts as the submodule where one exists."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.split(".")[0] == "objnerf"}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "objnerf":
            for alias in node.names:
                submodule = f"{node.module}.{alias.name}"
                found.add(submodule if submodule in known else node.module)
    return found


def floor_of(module: str) -> int:
    if module.endswith((".stage", ".__main__")):
        return TOP
    best, floor = "", None
    for index, prefixes in enumerate(FLOORS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > len(best):
                best, floor = prefix, index
    if floor is None and module in PACKAGE_ROOTS:
        return -1  # a namespace's own __init__: it must import nothing (checked below)
    assert floor is not None, f"{module} has no floor: add it to FLOORS"
    return floor


def import_graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports_of(path, known) - {name} for name, path in known.items()}


def test_every_module_has_a_floor_and_imports_only_downwards():
    graph = import_graph()
    upward = [f"{module} (floor {floor_of(module)}) imports {target} (floor {floor_of(target)})"
              for module, targets in graph.items() for target in targets if floor_of(target) > floor_of(module)]
    assert not upward, "\n".join(upward)
    assert all(not graph[root] for root in PACKAGE_ROOTS), {root: graph[root] for root in PACKAGE_ROOTS}


def test_the_kernels_are_the_ground_floor():
    graph = import_graph()
    assert not {t for m, ts in graph.items() if m.startswith("objnerf.kernels") for t in ts if not t.startswith("objnerf.kernels")}


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's components of ``graph`` (iterative: no recursion limit).

    >>> sorted(map(sorted, strongly_connected({"a": {"b"}, "b": {"a"}, "c": {"a"}})))
    [['a', 'b'], ['c']]
    """
    index, low, on_stack, stack, components, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter[0]
                    counter[0] += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    components.append(component)
    return components


def test_no_import_cycles():
    cycles = [sorted(c) for c in strongly_connected(import_graph()) if len(c) > 1]
    assert not cycles, cycles


STAGES = ("render", "poses", "masks", "train", "ingest", "report")


@pytest.mark.parametrize("stage", STAGES)
def test_each_stage_is_a_module_behind_a_thin_shim(stage: str):
    shim = (PACKAGE / stage / "__main__.py").read_text()
    code = [line for line in shim.splitlines() if line.strip() and not line.lstrip().startswith(("#", '"""'))]
    assert code == ["import objnerf.startup  # noqa: F401  (first: see its docstring)", f"from objnerf.{stage}.stage import main",
                    'if __name__ == "__main__":', "    main()"], shim
    assert (PACKAGE / stage / "stage.py").is_file()


def test_no_source_file_is_over_600_lines():
    sources = [*PACKAGE.rglob("*.py"), *(REPO / "tests").glob("*.py"), *(REPO / "benchmarks").glob("*.py")]
    long = {str(p.relative_to(REPO)): n for p in sources if (n := len(p.read_text().splitlines())) > 600}
    assert not long, long


def test_the_configs_and_kernel_sources_are_package_data():
    """What a wheel must carry for a stage to run from it (``pyproject.toml``'s package-data)."""
    from objnerf import kernels
    from objnerf.cli import CONF_DIR

    assert CONF_DIR.parent == PACKAGE and (CONF_DIR / "train.yaml").is_file()
    assert all(path.is_file() and path.parent == PACKAGE / "kernels" / "csrc" for path in kernels.SOURCES + kernels.HEADERS)


def test_a_stage_collects_garbage_again_once_its_imports_are_done(tmp_path: Path):
    """objnerf.startup holds the collector off for the imports only: the stage itself runs with it
    on, the imports' objects frozen out of its passes. Called from Python without the shim's
    import, a stage leaves the collector alone."""
    stage = ("from objnerf.cli import stage_main\n"
             "@stage_main('report')\ndef main(cfg):\n    print('collecting', gc.isenabled(), gc.get_freeze_count() > 10000)\n"
             f"sys.argv = ['report', 'hydra.run.dir={tmp_path}']\nmain()\n")
    for first, expected in (("import objnerf.startup\nimport gc, sys\nassert not gc.isenabled()\n", "collecting True True"),
                            ("import gc, sys\n", "collecting True False")):
        done = subprocess.run([sys.executable, "-c", first + stage], capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert done.returncode == 0, done.stderr[-2000:]
        assert expected in done.stdout, (first, done.stdout)
