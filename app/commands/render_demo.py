"""`gassidy render-demo`: build a Gaussian map from one synthetic RGB-D frame and render it.

Exercises the pieces the SLAM core stands on, on the built-in scene (no download): the
synthetic sequence, back-projection, GaussianMap, the renderer (colour, depth, visibility)
from the frame's own pose and from the next frame's pose, and the PLY writer.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from app.commands.config_args import add_config_args, config_from_args
from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import backproject_depth, se3_inverse
from gassidy_core.ply import save_ply
from gassidy_core.render import RenderSettings, render_map


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render-demo",
        help="build a Gaussian map from a synthetic frame, render it, write PNGs and a PLY",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("out/render_demo"), help="output folder (default: %(default)s)")
    p.add_argument("--variant", default="walking", help="synthetic variant (default: %(default)s)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--subsample", type=int, default=2, help="one Gaussian per N x N pixels (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    add_config_args(p)  # the render section applies, e.g. --set render.backend=reference
    p.set_defaults(func=run)


def map_from_frame(frame, subsample: int) -> GaussianMap:
    """One isotropic Gaussian per valid pixel of a subsampling grid, sized to cover its cell."""
    intr = frame.intrinsics
    points_cam, valid = backproject_depth(frame.depth_m, intr)
    grid = torch.zeros(intr.height, intr.width, dtype=torch.bool)
    grid[::subsample, ::subsample] = True
    keep = valid & grid.reshape(-1)
    c2w = torch.as_tensor(frame.gt_pose_c2w, dtype=torch.float32)
    pts = points_cam[keep] @ c2w[:3, :3].T + c2w[:3, 3]
    colors = torch.as_tensor(frame.rgb.reshape(-1, 3)[keep.numpy()], dtype=torch.float32) / 255.0
    # A cell of `subsample` pixels at depth z spans subsample * z / f metres.
    scales = points_cam[keep, 2] * subsample / intr.fx * 0.6
    ids = torch.zeros(intr.height * intr.width, dtype=torch.int64)
    for inst in frame.extras.get("instances", []):
        ids[torch.as_tensor(inst.mask.reshape(-1))] = inst.id
    return GaussianMap.from_points(pts, colors, scales, ids[keep], keyframe_id=0, opacity=0.9)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def _depth_vis(depth: np.ndarray, max_m: float = 5.0) -> np.ndarray:
    d8 = np.clip(depth / max_m * 255.0, 0, 255).astype(np.uint8)
    vis = cv2.applyColorMap(d8, cv2.COLORMAP_TURBO)
    vis[depth <= 0] = 0
    return vis


def run(args) -> int:
    cfg = config_from_args(args)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    seq = generate_sequence(args.variant, n_frames=2, width=args.width, height=args.height, seed=args.seed)
    t_synth = time.perf_counter() - t0
    frame, nxt = seq.frames
    gmap = map_from_frame(frame, args.subsample)
    settings = RenderSettings.from_config(cfg.render)
    results = {"variant": args.variant, "width": args.width, "height": args.height, "gaussians": len(gmap),
               "synth_s": round(t_synth, 2)}
    panels = []
    for label, f in (("same_pose", frame), ("next_pose", nxt)):
        viewmat = se3_inverse(torch.as_tensor(f.gt_pose_c2w, dtype=torch.float32))
        render_map(gmap, viewmat, f.intrinsics, settings)  # warm-up (first use builds the kernel)
        t1 = time.perf_counter()
        with torch.no_grad():
            o = render_map(gmap, viewmat, f.intrinsics, settings)
        ms = (time.perf_counter() - t1) * 1e3
        rgb = (o.color.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
        results[label] = {
            "backend": o.backend, "render_ms": round(ms, 1), "psnr_db": round(psnr(rgb, f.rgb), 2),
            "visible_gaussians": int(o.visible.sum()),
        }
        panels.append(np.concatenate([f.rgb[..., ::-1], rgb[..., ::-1], _depth_vis(o.depth.numpy())], axis=1))
    cv2.imwrite(str(out / "render_demo.png"), np.concatenate(panels, axis=0))
    save_ply(gmap, out / "map.ply")
    (out / "render_demo.json").write_text(json.dumps(results, indent=1) + "\n")
    print(f"map: {len(gmap)} Gaussians from one {args.width}x{args.height} '{args.variant}' frame")
    for label in ("same_pose", "next_pose"):
        r = results[label]
        print(f"{label:>10}: {r['backend']} render {r['render_ms']:.1f} ms, PSNR vs input {r['psnr_db']:.2f} dB, "
              f"{r['visible_gaussians']} Gaussians visible")
    print(f"wrote {out / 'render_demo.png'} (rows: same pose, next pose; input | render | depth), "
          f"{out / 'map.ply'}, {out / 'render_demo.json'}")
    return 0
