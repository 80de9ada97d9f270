"""The repository speaks of the product, not of how it was built.

Every tracked text file (``git ls-files``) is searched for words that belong to the
development process rather than to the product: iteration and ticket numbers, the
development machine and its speed by the hour, development sittings, and an internal brief
the repository does not contain (cite docs/design.md's section or the paper's instead). A
figure belongs next to what it measured ("measured on the BONN crowd slice: ..."), not
next to when.

Product uses stay legal: the viewer's browser client sessions (``app/viewer/session.py``,
``SlamSession``, "a viser client session") match none of the patterns, which name the
process word with the qualifier that makes it one; "rounding", ``round(x, 2)`` and "spec"
as in ``RunSpec`` do not match either (the brief's name is matched in capitals only).

This file is scanned too: its patterns and samples write one letter of each word in
brackets (``[r]ound``: a character class in a pattern, removed by :func:`_spoken` in a
sample), so they do not spell the words they look for.

Skipped, with the reason:

- binary files (a NUL byte or text that is not UTF-8): no prose in them;
- ``docs/benchmarks/*.json``: machine-written records, each the ``--json`` output of a
  script in ``benchmarks/``, holding the command line and paths the run was given
  verbatim; rewriting them would falsify the record (the docs pages that cite them are
  scanned).
"""
from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_IGNORE_CASE = [
    r"(?<![a-z])[r]ounds?[ _-]?#?\d+",                                   # an iteration number, also in a file name
    r"\b(?:this|that|previous|last|next|earlier|later|speed) [r]ound\b",  # an iteration named by when
    r"\b[s]tops? ?#?\d+\b",                                             # a stop number
    r"\b[i]ssues? ?#?\d+",                                              # a ticket number
    r"\b[i]ssue's\b",                                                   # a ticket's target
    r"\b(?:speed|renderer|real-data|viewer|soak) [i]ssue\b",            # a ticket by its subject
    r"\b(?:slow|slower|fast|faster) [h]ours?\b",                        # the machine's speed by the hour
    r"\b(?:this|previous|earlier|last|next|later|development|dev|coding|working) [s]essions?\b",
]
_CASE_SENSITIVE = [
    r"\b[V]Ms?\b",                                                      # the development machine
    r"\b[S]PEC\b",                                                      # the internal brief, any section
]
PATTERNS = [re.compile(p, re.IGNORECASE) for p in _IGNORE_CASE] + [re.compile(p) for p in _CASE_SENSITIVE]


def _spoken(sample: str) -> str:
    """A sample as it would stand in a file: the bracketed letter without its brackets."""
    return sample.replace("[", "").replace("]", "")


def _skipped(path: str) -> bool:
    return path.startswith("docs/benchmarks/") and path.endswith(".json")


def _text(path: Path) -> str | None:
    try:
        data = path.read_bytes()
    except (FileNotFoundError, IsADirectoryError):  # deleted in the working tree, or a submodule
        return None
    if b"\0" in data[:8192]:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _tracked_files() -> list[str]:
    if shutil.which("git") is None:
        pytest.skip("git is not installed: the tracked files cannot be listed")
    proc = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"not a git checkout ({proc.stderr.decode(errors='replace').strip()})")
    return [p for p in proc.stdout.decode("utf-8").split("\0") if p]


def hits_in(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line of ``text`` with a process word."""
    return [(i, line) for i, line in enumerate(text.splitlines(), 1) if any(p.search(line) for p in PATTERNS)]


def test_the_patterns_find_process_words_and_leave_product_words_alone():
    for bad in ("measured in [r]ound 6", "speed_crowd_[r]ound7.json is the record", "before this [r]ound",
                "[s]top 21's CI", "the speed [i]ssue", "[i]ssue 11, target 3", "see [i]ssue #4",
                "the [i]ssue's target", "on the [V]M", "2-core [V]Ms", "in a slow [h]our",
                "this [s]ession's second hour", "the previous [s]ession", "[S]PEC §5",
                "as [S]PEC section 3 reads", "[S]PEC.md"):
        bad = _spoken(bad)
        assert hits_in(bad), bad
    for good in ("app/viewer/session.py holds SlamSession", "a viser client session per browser tab",
                 "each tab's session is dropped when it closes", "rounding error in R R^T", "round(x, 2)",
                 "RunSpec(spec.out_dir)", "the spec of a run", "an EPYC virtual CPU", "the crowd slice",
                 "stop after the current frame", "1.5 in one hour as in another",
                 "around 5 frames", "the background 3 cm behind"):
        assert not hits_in(good), good


def test_tracked_files_speak_of_the_product():
    files = _tracked_files()
    assert "README.md" in files
    found, scanned = [], 0
    for rel in files:
        if _skipped(rel):
            continue
        text = _text(ROOT / rel)
        if text is None:
            continue
        scanned += 1
        found += [f"{rel}:{n}: {line.strip()[:160]}" for n, line in hits_in(text)]
    assert scanned > 50, f"only {scanned} text files scanned"
    assert not found, "process words in product files (say the product fact instead):\n" + "\n".join(found)
