"""The repository speaks of the product, not of how it was built.

Every tracked text file (``git ls-files``) is searched for words that belong to the
development process rather than to the product: iteration numbers ("round 6", "round6",
"this round", "the speed round"), stop and ticket numbers ("stop 21", "issue 11",
"issue #4", "the issue's target"), the development machine ("VM"), its speed by the hour
("a slow hour"), development sessions ("this session", "the previous session") and an
internal brief the repository does not contain (``SPEC``, ``SPEC §4``, ``SPEC.md``: cite
docs/design.md's section or the paper's instead). A figure belongs next to what it measured
("measured on the BONN crowd slice: ..."), not next to when.

Product uses stay legal: the viewer's browser client sessions (``app/viewer/session.py``,
``SlamSession``, "a viser client session") match none of the patterns, which name the
process word with the qualifier that makes it one; "rounding", ``round(x, 2)`` and "spec"
as in ``RunSpec`` do not match either (``SPEC`` is matched in capitals only).

Skipped, with the reason:

- binary files (a NUL byte or text that is not UTF-8): no prose in them;
- ``docs/benchmarks/*.json``: machine-written records, each the ``--json`` output of a
  script in ``benchmarks/``, holding the command line and paths the run was given
  verbatim; rewriting them would falsify the record (the docs pages that cite them are
  scanned);
- this file, whose docstring and patterns name the words it looks for.
"""
from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SELF = Path(__file__).resolve().relative_to(ROOT).as_posix()

_IGNORE_CASE = [
    r"(?<![a-z])rounds?[ _-]?#?\d+",                                   # round 6, round6, x_round7.json
    r"\b(?:this|that|previous|last|next|earlier|later|speed) round\b",  # this round, the speed round
    r"\bstops? ?#?\d+\b",                                             # stop 21
    r"\bissues? ?#?\d+",                                              # issue 11, issue #4
    r"\bissue's\b",                                                   # the target
    r"\b(?:speed|renderer|real-data|viewer|soak) issue\b",            # the speed issue
    r"\b(?:slow|slower|fast|faster) hours?\b",                        # in a slow hour
    r"\b(?:this|previous|earlier|last|next|later|development|dev|coding|working) sessions?\b",
]
_CASE_SENSITIVE = [
    r"\bVMs?\b",                                                      # the VM
    r"\bSPEC\b",                                                      # SPEC §4, SPEC section 5, SPEC.md
]
PATTERNS = [re.compile(p, re.IGNORECASE) for p in _IGNORE_CASE] + [re.compile(p) for p in _CASE_SENSITIVE]


def _skipped(path: str) -> bool:
    return path == SELF or (path.startswith("docs/benchmarks/") and path.endswith(".json"))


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
    for bad in ("measured in round 6", "speed_crowd_round7.json is the record", "before this round",
                "stop 21's CI", "the speed issue", "issue 11, target 3", "see issue #4", "the issue's target",
                "on the VM", "2-core VMs", "in a slow hour", "this session's second hour",
                "the previous session", "SPEC §5", "as SPEC section 3 reads", "SPEC.md"):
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
