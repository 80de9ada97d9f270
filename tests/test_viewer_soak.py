"""A short run of benchmarks/viewer_soak.py: the viewer on a tiny synthetic run (64x48,
20 coarse iterations) for 90 s, one headless Chromium tab that connects, scrubs the frame slider,
changes θ, closes and opens again. No frame may be lost between the core and
trajectory.txt / decisions.jsonl, the server may log no exception, the tab must reconnect
and the server must drop every closed tab. (Memory growth is the long soak's business:
90 s is all warm-up.) It runs in its own process, as a user runs it."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from app.viewer.headless import missing_reason

_MISSING = missing_reason()
pytestmark = pytest.mark.skipif(_MISSING is not None, reason=f"soak test skipped: {_MISSING}")

SOAK = Path(__file__).resolve().parents[1] / "benchmarks" / "viewer_soak.py"


@pytest.mark.slow
def test_short_soak_loses_no_frame_and_reconnects(tmp_path):
    out = tmp_path / "result.json"
    argv = [sys.executable, str(SOAK), "--minutes", "1.5", "--tabs", "1", "--json", str(out), "--out", str(tmp_path / "work"),
            "--cycle-s", "6", "--action-s", "4",   # one action a visit: a reconnect even on a busy machine
            "--sample-s", "2", "--tab-timeout-s", "25", "--viewport", "640x480"]
    # 64x48, but not the fastest settings: frames every few hundred ms would keep the page
    # busy redrawing, and one visit's actions would outlast the tab phase.
    for kv in ("data.width=64", "data.height=48", "tracking.coarse_iters=20"):
        argv += ["--set", kv]
    # Its own process, as a user runs it: nothing the suite's earlier tests left in this one
    # (servers, browser drivers, threads) can slow the tab's visits or count as its exception.
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=SOAK.parents[1])
    assert out.is_file(), proc.stderr[-3000:]   # the exit code also covers the memory target, not asserted here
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
    assert t["reconnects"] >= 1 and t["failed_connects"] == 0, json.dumps(t, default=str)[:4000]
    assert t["disconnects_not_dropped"] == 0 and t["clients_after_tabs"] == 0
    assert len(r["rss_series"]) >= 5
