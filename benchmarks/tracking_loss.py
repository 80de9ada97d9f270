"""One tracking iteration with the per-set loss sums compiled vs in PyTorch ops.

    python benchmarks/tracking_loss.py --repeats 3

A map fitted to the first frame of synthetic/walking (640x480 rendered, 320x240
processed, seeded densely to about 35k Gaussians), then the coarse phase (40 iterations
at the default 160x120 tracking resolution) on the second frame, alternating
``losses.USE_COMPILED_SUMS`` so that machine load hits both alike. Prints ms per iteration.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)

    from app.bench.machine import cpu_model
    from gassidy_core.config import load_config
    from gassidy_core.data.synthetic.dataset import SyntheticDataset
    from gassidy_core.geometry import se3_inverse
    from gassidy_core.slam import losses
    from gassidy_core.slam.system import SlamSystem, id_image_from_instances
    from gassidy_core.slam.tracking import make_tracking_frame

    ds = SyntheticDataset("walking", n_frames=40, width=320, height=240, source_width=640, source_height=480)
    cfg = load_config("synthetic", ["mapping.init_iters=20", "mapping.downsample_first=8"])
    system = SlamSystem(cfg, ds.intrinsics)
    f0, f1 = ds[0], ds[1]
    system.process(f0, f0.extras["instances"])
    ids = id_image_from_instances(f1.extras["instances"], f1.depth_m.shape)
    present = sorted({i.id for i in f1.extras["instances"]})
    tf = make_tracking_frame(f1.rgb, f1.depth_m, ids, present, ds.intrinsics, 0.9, cfg.tracking.resolution_scale)
    T = se3_inverse(torch.as_tensor(system.poses_c2w[-1]))
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(args.repeats):
        for compiled in (True, False):
            losses.USE_COMPILED_SUMS = compiled
            t0 = time.perf_counter()
            res, _ = system.tracker.coarse(system.gaussians, T, tf)
            times[compiled].append((time.perf_counter() - t0) / res.iterations * 1e3)
    print(f"# {cpu_model()}, torch {torch.__version__} ({torch.get_num_threads()} threads); "
          f"{len(system.gaussians)} Gaussians, tracking at {tf.rgb.shape[1]}x{tf.rgb.shape[0]}")
    for compiled in (True, False):
        v = times[compiled]
        print(f"{'compiled sums' if compiled else 'PyTorch ops':<14} {statistics.median(v):6.2f} ms / iteration "
              f"(median of {len(v)}: {', '.join(f'{x:.2f}' for x in v)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
