"""Renderer speed and memory: forward / backward time and peak memory per backend, scene
size and resolution, plus one "tracking iteration" (render + L1 loss + backward to the
pose only).

    python benchmarks/render.py                 # full table (a few minutes)
    python benchmarks/render.py --quick         # CPU kernel, N = 30k, 320x240 + 160x120
    python benchmarks/render.py --json out.json
    python benchmarks/render.py --profile       # kernel phases of a tracking iteration

Scenes: N random anisotropic Gaussians in front of a TUM-fr3-like camera, 2-4 m deep,
their size chosen so that about 25 alpha >= 1/255 footprints overlap each pixel at every N.
Each record runs in a fresh subprocess so its peak memory (``peak_mb``: growth of the
process's peak resident set over the state just before the first render, i.e. the
renderer's buffers, outputs, autograd state and gradients) is not hidden by earlier ones.
Times are medians of ``--repeats`` runs after one warm-up.
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import resource
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

TARGET_OVERLAP = 25.0
FULL = dict(fx=535.4, fy=539.2, cx=320.1, cy=247.6, width=640, height=480)
SIZES = [(640, 480), (320, 240), (160, 120)]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


class PeakRSS:
    """Peak resident set size while active, sampled every millisecond by a thread."""

    def __init__(self) -> None:
        self.peak = _rss_mb()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.001):
            self.peak = max(self.peak, _rss_mb())

    def __enter__(self) -> "PeakRSS":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_mb())


def make_scene(n: int, seed: int = 0):
    """Random anisotropic Gaussians with ~TARGET_OVERLAP footprints per pixel at 640x480."""
    import torch

    from gassidy_core.camera import Intrinsics
    from gassidy_core.render.model import RenderSettings
    from gassidy_core.render.reference import project

    intr = Intrinsics(**FULL)
    g = torch.Generator().manual_seed(seed)
    z = 2.0 + 2.0 * torch.rand(n, generator=g)
    u = torch.rand(n, generator=g) * intr.width
    v = torch.rand(n, generator=g) * intr.height
    means = torch.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1)
    quats = torch.randn(n, 4, generator=g)
    log_aniso = 0.35 * torch.randn(n, 3, generator=g)
    colors = torch.rand(n, 3, generator=g)
    opacity_logits = 0.5 * torch.randn(n, generator=g) - 0.5
    opacity = torch.sigmoid(opacity_logits)
    q_max = 2.0 * torch.log((255.0 * opacity).clamp_min(1.0))

    def overlap(log_s: float) -> float:
        # Mean footprint count per pixel: sum of the alpha >= 1/255 ellipse areas / image area.
        _, cov2d, _, _ = project(means, quats, log_s + log_aniso, torch.eye(4), intr, RenderSettings())
        area = math.pi * q_max * torch.sqrt(torch.linalg.det(cov2d))
        return float(area.sum()) / (intr.width * intr.height)

    lo, hi = math.log(1e-4), math.log(1.0)  # bisection on the common log-scale offset
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if overlap(mid) < TARGET_OVERLAP else (lo, mid)
    log_scales = 0.5 * (lo + hi) + log_aniso
    return means, quats, log_scales, colors, opacity_logits


def run_record(backend: str, kind: str, n: int, width: int, height: int, repeats: int) -> dict:
    import torch

    from gassidy_core.camera import Intrinsics
    from gassidy_core.geometry import se3_exp
    from gassidy_core.render import RenderSettings, render
    from gassidy_core.render import cpu as cpu_ext

    if backend == "cpu":
        cpu_ext.load_extension()
    settings = RenderSettings(backend=backend)
    intr = Intrinsics(**FULL).scaled(width, height)
    scene = make_scene(n)
    T0 = torch.eye(4)
    if kind == "track_iter":
        with torch.no_grad():
            target = render(*scene, se3_exp(torch.tensor([0.01, -0.01, 0.02, 0.01, 0.005, -0.01])) @ T0, intr, settings)
        target_color, target_depth = target.color, target.depth
    rss0 = _rss_mb()
    fwd, bwd = [], []
    sampler = PeakRSS().__enter__()
    for i in range(repeats + 1):
        if kind == "render":
            leaves = [p.clone().requires_grad_(True) for p in scene]
            viewmat = T0.clone().requires_grad_(True)
            t0 = time.perf_counter()
            out = render(*leaves, viewmat, intr, settings)
            loss = out.color.sum() + out.depth.sum() + out.alpha.sum()
        else:
            xi = torch.zeros(6, requires_grad=True)
            t0 = time.perf_counter()
            out = render(*scene, se3_exp(xi) @ T0, intr, settings)
            valid = target_depth > 0
            loss = 0.9 * (out.color - target_color).abs().mean() + 0.1 * (out.depth - target_depth)[valid].abs().mean()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        if i > 0:  # the first run is a warm-up
            fwd.append((t1 - t0) * 1e3)
            bwd.append((t2 - t1) * 1e3)
        contrib = float(out.visible_counts.sum()) / (width * height)
        del out, loss
    sampler.__exit__(None, None, None)
    return {
        "backend": backend, "kind": kind, "n": n, "width": width, "height": height,
        "forward_ms": round(statistics.median(fwd), 2), "backward_ms": round(statistics.median(bwd), 2),
        "peak_mb": round(sampler.peak - rss0, 1),
        "contrib_per_px": round(contrib, 1),
    }


def plan(quick: bool) -> list[tuple[str, str, int, int, int]]:
    if quick:
        return [("cpu", "render", 30000, w, h) for w, h in SIZES[1:]] + [
            ("cpu", "track_iter", 30000, w, h) for w, h in SIZES[1:]
        ]
    jobs = [("cpu", "render", n, w, h) for n in (10000, 30000, 100000) for w, h in SIZES]
    # The dense reference is O(pixels x N) in time and memory (2.3 GB at 160x120, N=10k;
    # ~9 GB at 320x240), so it is measured at the smallest size only.
    jobs += [("reference", "render", 10000, 160, 120)]
    jobs += [("cpu", "track_iter", 30000, w, h) for w, h in SIZES[1:]]
    return jobs


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    import torch

    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads)"


PHASES = ["project", "bin", "rasterize", "raster backward", "reduce", "project backward"]


def profile_phases(repeats: int) -> int:
    """Median per-phase times printed by the kernel (GASSIDY_RASTER_PROFILE=1)."""
    import os

    env = dict(os.environ, GASSIDY_RASTER_PROFILE="1")
    table = {}
    for w, h in SIZES[::-1]:
        cmd = [sys.executable, __file__, "--repeats", str(repeats), "--_one", "cpu", "track_iter", "30000", str(w), str(h)]
        res = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if res.returncode != 0:
            print(res.stderr, file=sys.stderr)
            return 1
        times: dict[str, list[float]] = {k: [] for k in PHASES}
        for line in res.stderr.splitlines():
            if line.startswith("[raster]") and line.rstrip().endswith("ms"):
                name, ms = line[len("[raster]"):].rsplit(None, 2)[0].strip(), float(line.split()[-2])
                if name in times:
                    times[name].append(ms)
        table[f"{w}x{h}"] = {k: statistics.median(v) for k, v in times.items() if v}
    print(f"{'phase (ms)':<20}" + "".join(f"{k:>10}" for k in table))
    for phase in PHASES:
        print(f"{phase:<20}" + "".join(f"{table[k].get(phase, float('nan')):>10.2f}" for k in table))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="CPU kernel only, N=30k, 320x240 and 160x120")
    parser.add_argument("--json", type=Path, help="write the records to this JSON file")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per record (median reported)")
    parser.add_argument("--profile", action="store_true",
                        help="per-phase kernel times of a tracking iteration (N=30k) at each size")
    parser.add_argument("--_one", nargs=5, help=argparse.SUPPRESS)  # internal: run one record
    args = parser.parse_args(argv)

    if args._one:
        backend, kind, n, w, h = args._one
        print(json.dumps(run_record(backend, kind, int(n), int(w), int(h), args.repeats)))
        return 0

    print(f"# machine: {machine()}")
    if args.profile:
        return profile_phases(args.repeats)
    print(f"{'backend':<10}{'kind':<12}{'N':>8}{'size':>10}{'fwd ms':>9}{'bwd ms':>9}{'sum ms':>9}{'peak MB':>9}{'contrib/px':>11}")
    records = []
    for backend, kind, n, w, h in plan(args.quick):
        repeats = min(args.repeats, 5) if backend == "reference" else args.repeats
        cmd = [sys.executable, __file__, "--repeats", str(repeats), "--_one", backend, kind, str(n), str(w), str(h)]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            print(f"{backend} {kind} {n} {w}x{h} failed:\n{res.stderr}", file=sys.stderr)
            return 1
        rec = json.loads(res.stdout.strip().splitlines()[-1])
        records.append(rec)
        print(f"{backend:<10}{kind:<12}{n:>8}{f'{w}x{h}':>10}{rec['forward_ms']:>9.1f}{rec['backward_ms']:>9.1f}"
              f"{rec['forward_ms'] + rec['backward_ms']:>9.1f}{rec['peak_mb']:>9.1f}{rec['contrib_per_px']:>11.1f}",
              flush=True)
    for ref in [r for r in records if r["backend"] == "reference"]:
        cpu = next((r for r in records if r["backend"] == "cpu" and r["kind"] == ref["kind"] and r["n"] == ref["n"]
                    and r["width"] == ref["width"]), None)
        if cpu:
            ratio = (cpu["forward_ms"] + cpu["backward_ms"]) / (ref["forward_ms"] + ref["backward_ms"])
            print(f"cpu / reference, N={ref['n']} {ref['width']}x{ref['height']}: {ratio:.4f} "
                  f"(the kernel is {1 / ratio:.0f}x faster)")
    if args.json:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
