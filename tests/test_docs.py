"""What users read holds no development history: no temporary or machine-local paths, no commit
hashes as evidence, no issue numbers; the README stays a README and every doc it lists exists."""

from __future__ import annotations

import re
import subprocess

import pytest

from tests.conftest import REPO

# built from parts, so that this file does not match itself
LOCAL_PATH = re.compile("(?<![\\w.])/(" + "|".join(["tm" + "p", "wo" + "rk", "ro" + "ot", "ho" + "me"]) + ")/")
# a commit hash: a 7-to-40-character hex word with a digit and a letter (a plain number is not one)
COMMIT = re.compile(r"\b(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b")
ORDINALS = ("first second third fourth fifth sixth seventh eighth ninth tenth eleventh twelfth thirteenth fourteenth "
            "fifteenth sixteenth seventeenth eighteenth nineteenth twentieth").split()
HISTORY = re.compile(r"\b[Ii]ssue " + r"\d+|\b(" + "|".join(ORDINALS) + r"|\d+(st|nd|rd|th)) " + r"round\b|\bjourn" + "al\\b")


def tracked(*patterns: str) -> list[str]:
    out = subprocess.run(["git", "-C", str(REPO), "ls-files", "--cached", "--others", "--exclude-standard", *patterns],
                         capture_output=True, text=True, check=True).stdout.split()
    return [path for path in out if (REPO / path).is_file()]


USER_FILES = ["README.md", "docs/*.md", "objnerf/conf/*", "workflow/*", "Makefile", "Snakefile", "pyproject.toml",
              "benchmarks/*", ".ci/*"]
SOURCES = ["objnerf/*.py", "objnerf/*.cpp", "objnerf/*.h", "tests/*.py"]


def hits(pattern: re.Pattern, paths: list[str]) -> list[str]:
    found = []
    for path in paths:
        for number, line in enumerate((REPO / path).read_text(errors="replace").splitlines(), 1):
            if pattern.search(line):
                found.append(f"{path}:{number}: {line.strip()[:120]}")
    return found


def test_no_temporary_or_machine_local_paths():
    paths = [p for p in tracked(*USER_FILES, *SOURCES, "docs/*") if not p.endswith((".png", ".svg"))]
    assert len(paths) > 50, "the file list is wrong"
    assert not hits(LOCAL_PATH, paths), "say what the command is, not where it ran:\n" + "\n".join(hits(LOCAL_PATH, paths))


def test_no_commit_hashes_or_issue_numbers_in_what_users_read():
    """Which commit made a result belongs beside the result (``docs/results/*/``), not in the
    guides, the configs or the code."""
    paths = [p for p in tracked(*USER_FILES, *SOURCES)
             if not p.endswith((".png", ".svg", ".lock")) and not p.startswith("docs/results/") and p != "tests/test_docs.py"]
    found = hits(COMMIT, paths) + hits(HISTORY, paths)
    assert not found, "\n".join(found)


def test_the_patterns_catch_what_they_are_for():
    assert LOCAL_PATH.search("git clone . /" + "tmp/fresh21") and not LOCAL_PATH.search("results/tmp/x")
    assert COMMIT.search("at commit f16d49e") and not COMMIT.search("2654435761") and not COMMIT.search("deadbeef-free")
    assert not COMMIT.search("added") and HISTORY.search("see issue " + "14") and not HISTORY.search("in rounds of 16")
    assert HISTORY.search("docs/performance.md, fourth " + "round") and not HISTORY.search("must round exactly")


def test_the_readme_is_short_and_lists_every_guide():
    readme = (REPO / "README.md").read_text()
    assert len(readme.splitlines()) <= 300
    guides = sorted(p.name for p in (REPO / "docs").glob("*.md"))
    assert guides and all(f"(docs/{name})" in readme for name in guides), [g for g in guides if f"(docs/{g})" not in readme]
    assert (REPO / "LICENSE").is_file() and "```bibtex" in readme


def test_the_performance_page_is_short():
    assert len((REPO / "docs" / "performance.md").read_text().splitlines()) <= 200


@pytest.mark.parametrize("doc", ["README.md", *sorted(str(p.relative_to(REPO)) for p in (REPO / "docs").glob("*.md"))])
def test_every_relative_link_resolves(doc: str):
    text = (REPO / doc).read_text()
    links = [target.split("#")[0] for target in re.findall(r"\]\(([^)\s]+)\)", text)
             if not target.startswith(("http", "#", "mailto:"))]
    missing = [t for t in links if t and not ((REPO / doc).parent / t).exists()]
    assert not missing, missing


DECIMAL = re.compile(r"(?<![\w.])-?\d+\.\d+(?![\w.])")


def section(text: str, heading: str) -> str:
    """The body of a ``## heading`` section: up to the next ``## `` heading."""
    start = text.index(f"\n## {heading}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def report_numbers(folder: str) -> set[str]:
    return {n for name in ("findings.md", "table2.md", "surface.md") if (REPO / folder / name).is_file()
            for n in DECIMAL.findall((REPO / folder / name).read_text())}


@pytest.mark.parametrize("doc, heading, folder", [
    ("docs/results.md", "Findings of the study", "docs/results/study"),
    ("docs/results.md", "Ours, beyond the paper", "docs/results/study"),
    ("docs/results.md", "What the default run already shows", "docs/results/smoke"),
    ("README.md", "Results", "docs/results/study"),
])
def test_the_quoted_results_are_the_reports_numbers(doc: str, heading: str, folder: str):
    """The verdicts quote a committed report: every decimal number they give is printed there
    (a number copied by hand and mistyped, or left from an older study, is not)."""
    quoted = DECIMAL.findall(section((REPO / doc).read_text(), heading))
    assert quoted, f"{doc}, {heading}: no numbers found: the section or the pattern is wrong"
    missing = sorted(set(quoted) - report_numbers(folder))
    assert not missing, f"{doc}, {heading}: not in {folder}'s findings.md, table2.md or surface.md: {missing}"


def test_the_number_check_catches_a_mistyped_number():
    assert DECIMAL.findall("0.420 -> 2.354 cm, 98.4 %, x2.12, v1.2.3, 3.") == ["0.420", "2.354", "98.4"]
