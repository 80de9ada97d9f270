"""The README's two set-up commands: the first opens the live viewer (the front door),
the test command is exactly what CI (`.ci/run`) runs."""
from __future__ import annotations

import re
import shlex
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _code_blocks(text: str) -> list[str]:
    return [b.strip() for b in re.findall(r"^```[a-z]*\n(.*?)^```", text, flags=re.S | re.M)]


def test_first_readme_command_installs_and_opens_the_viewer():
    first = _code_blocks((ROOT / "README.md").read_text(encoding="utf-8"))[0]
    steps = [shlex.split(step) for step in first.split("&&")]
    assert steps[0][:3] == ["python3", "-m", "venv"], first
    assert any(s[:2] == [".venv/bin/pip", "install"] and "-e" in s for s in steps), first
    # the last step starts the viewer on the built-in scene: no dataset, no download
    assert steps[-1] == [".venv/bin/gassidy-viewer"], first


def test_ci_runs_the_readme_test_command_verbatim():
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    command = [ln for ln in ci.splitlines() if ln.strip() and not ln.startswith(("#", "set ", "cd "))][-1].strip()
    assert "pytest" in command
    assert command in _code_blocks((ROOT / "README.md").read_text(encoding="utf-8")), command
