"""The settings that make a SLAM run take seconds in the tests (not a test module): a
64x48 processing size and a handful of tracking and mapping iterations."""
from __future__ import annotations

W, H = 64, 48
FAST = ["tracking.coarse_iters=5", "tracking.fine_max_iters=5", "mapping.init_iters=10", "mapping.iters=5",
        f"data.width={W}", f"data.height={H}"]
FAST_ARGS = [a for kv in FAST for a in ("--set", kv)]   # the same as `gassidy run` arguments
