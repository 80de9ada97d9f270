"""A short run of benchmarks/viewer_soak.py: the viewer on a tiny synthetic run (64x48, the
fast settings) for 60 s, one headless Chromium tab that connects, scrubs the frame slider,
changes θ, closes and opens again. No frame may be lost between the core and
trajectory.txt / decisions.jsonl, the server may log no exception, the tab must reconnect
and the server must drop every closed tab. (Memory growth is the long soak's business:
a minute is all warm-up.)"""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from fast_settings import FAST

from app.viewer.headless import missing_reason

_MISSING = missing_reason()
pytestmark = pytest.mark.skipif(_MISSING is not None, reason=f"soak test skipped: {_MISSING}")

SOAK = Path(__file__).resolve().parents[1] / "benchmarks" / "viewer_soak.py"


def _soak_module():
    spec = importlib.util.spec_from_file_location("viewer_soak", SOAK)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_short_soak_loses_no_frame_and_reconnects(tmp_path):
    soak = _soak_module()
    out = tmp_path / "result.json"
    argv = ["--minutes", "1.0", "--tabs", "1", "--json", str(out), "--out", str(tmp_path / "work"),
            "--cycle-s", "6", "--action-s", "4",   # one action a visit: a reconnect even on a busy machine
            "--sample-s", "2", "--tab-timeout-s", "40", "--viewport", "640x480"]
    for kv in FAST:
        argv += ["--set", kv]
    soak.main(argv)   # the exit code also covers the memory target, not asserted here
    r = json.loads(out.read_text())
    for key in ("frames_processed", "frames_written", "lost_frames", "rss_mb_start", "rss_mb_end", "rss_growth_mb",
                "server_exceptions", "fps_with_tabs", "fps_without_tabs"):
        assert key in r, key
    assert r["frames_processed"] > 0
    assert r["lost_frames"] == 0 and r["frames_written"] == r["frames_processed"]
    assert r["frames"]["decisions_frames_contiguous"] and r["frames"]["timestamps_match"]
    assert r["frames"]["live_checks_files_behind"] == 0
    assert r["server_exceptions"] == 0, r["server_log"]["exceptions"]
    t = r["tabs_detail"]
    assert t["reconnects"] >= 1 and t["failed_connects"] == 0, t["connect_log"]
    assert t["disconnects_not_dropped"] == 0 and t["clients_after_tabs"] == 0
    assert len(r["rss_series"]) >= 5
