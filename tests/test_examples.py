"""Every numbered example in examples/ runs, as a user would run it, and says something useful.

The examples are found by glob (``examples/[0-9][0-9]_*.py``), so a new one cannot go
untested. Each declares the arguments it is tested with as a module-level ``TEST_ARGS``
list (read here with ``ast``, without importing the example): small frames and few
iterations, a few seconds each. Each runs as its own process in a temporary folder that
is also its ``TMPDIR``, so the outputs it writes to "a new temporary folder" land there
and are checked: every run's metrics.json without an error, and on stdout an ATE in cm.
Some examples have checks of their own (``EXPECTED``). The viewer example runs headless:
its server needs no browser and ``--exit-when-done`` closes it when the run ends.
"""
from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("[0-9][0-9]_*.py"))

#: Generous: a first run on a machine builds the CPU kernel (about a minute on 2 cores).
TIMEOUT_S = 600

ATE = re.compile(r"ATE RMSE (\d+\.\d+) cm")

#: Per example, patterns its output must contain besides an ATE.
EXPECTED = {
    "00_run_a_sequence": [r"processed 8 frames of synthetic/walking", r"^\s+1 person: (excluded|used)",
                          r"^\s+trajectory\.txt$", r"^\s+metrics\.json$", r"^\s+map\.ply$"],
    "01_your_own_recording": [r"demo recording written to .*my_recording", r"wrote .*intrinsics\.json",
                              r"6 frames, processed at 64x48", r"ground truth: yes",
                              r"from the shell: gassidy run --path \S+my_recording"],
    "02_embed_the_viewer": [r"viewer: open http://localhost:\d+", r"^frame\s+0 keyframe: person#1",
                            r"^frame\s+5\b", r"run finished: 6 frames", r"viewer closed"],
    "03_sweep_theta": [r"^\| 0\.9 \| \d+\.\d+ \|", r"^\| 0\.999 \| \d+\.\d+ \|"],
}


def _module(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def declared_args(path: Path) -> list[str]:
    """The example's module-level ``TEST_ARGS = [...]`` (a literal list of strings)."""
    for node in _module(path).body:
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(isinstance(t, ast.Name) and t.id == "TEST_ARGS" for t in targets):
                value = ast.literal_eval(node.value)
                assert isinstance(value, list) and all(isinstance(a, str) for a in value), \
                    f"{path.name}: TEST_ARGS must be a list of strings"
                return value
    pytest.fail(f"{path.name} declares no TEST_ARGS = [...]: the arguments that make it run in seconds")


def test_there_are_examples_and_each_says_what_it_shows_and_how_to_run_it():
    assert len(EXAMPLES) >= 3, [p.name for p in EXAMPLES]
    for path in EXAMPLES:
        doc = ast.get_docstring(_module(path))
        assert doc and len(doc) > 200, f"{path.name}: a module docstring saying what it shows"
        assert f"python examples/{path.name}" in doc, f"{path.name}: the docstring shows how to run it"
        assert "argparse" in path.read_text(encoding="utf-8"), f"{path.name}: options through argparse"
        declared_args(path)


def test_every_example_has_its_own_checks_or_only_the_common_ones():
    unknown = set(EXPECTED) - {p.stem for p in EXAMPLES}
    assert not unknown, f"checks for examples that do not exist: {sorted(unknown)}"


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs(path: Path, tmp_path: Path):
    env = dict(os.environ, TMPDIR=str(tmp_path), PYTHONIOENCODING="utf-8")
    cmd = [sys.executable, str(path), *declared_args(path)]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, encoding="utf-8",
                         timeout=TIMEOUT_S)
    shown = f"$ {' '.join(cmd)}\n--- stdout\n{res.stdout[-4000:]}\n--- stderr\n{res.stderr[-4000:]}"
    assert res.returncode == 0, shown
    assert "Traceback" not in res.stderr, shown

    ates = [float(v) for v in ATE.findall(res.stdout)]
    assert ates, "no 'ATE RMSE <number> cm' in the output\n" + shown
    assert all(0.0 <= a < 100.0 for a in ates), shown
    for pattern in EXPECTED.get(path.stem, []):
        assert re.search(pattern, res.stdout, re.MULTILINE), f"{pattern!r} not in the output\n{shown}"

    metrics = sorted(tmp_path.rglob("metrics.json"))
    assert metrics, "no run folder with metrics.json under the temporary folder\n" + shown
    for m in metrics:
        record = json.loads(m.read_text())
        assert record["error"] is None and not record["interrupted"], (m, record["error"])
        assert record["n_frames"] > 0
        assert (m.parent / "trajectory.txt").is_file() and (m.parent / "decisions.jsonl").is_file()
    if path.stem == "01_your_own_recording":
        assert list(tmp_path.rglob("my_recording/intrinsics.json")), "the recording's intrinsics.json"
    if path.stem == "03_sweep_theta":
        assert len(metrics) == len(declared_args(path)[1].split(",")), [str(m) for m in metrics]
