"""`gassidy export RUN --out DIR`: a finished run as a mesh and a trajectory other programs open.

    gassidy export runs/walking --out runs/walking/export
    gassidy export runs/crowd --out exports/crowd --every 2 --y-up

RUN is any `gassidy run` output folder, or the viewer's (``runs/viewer``). Writes
DIR/background.glb and background.ply (the static map as a coloured triangle mesh, without
every object the run excluded in any frame), DIR/trajectory.glb (a frustum per keyframe and
the path), DIR/scene.glb (both) and DIR/export.json; how the mesh is made:
gassidy_core/run_export.py.

Exit codes: 0 done, 2 bad input (a missing or unreadable map.ply, a run without keyframes,
unknown intrinsics; printed by app/cli.py as one line naming the file), 130 interrupted.
"""
from __future__ import annotations

import argparse
import sys


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "export",
        help="mesh of the static map (GLB, PLY) and camera trajectory (GLB) of a finished run",
        description=(
            "Render the run's map without the objects it excluded (in any frame) at every keyframe, turn each "
            "render's covered pixels into triangles, and write DIR/background.glb, DIR/background.ply, "
            "DIR/trajectory.glb (a frustum per keyframe and the path), DIR/scene.glb (both) and DIR/export.json, "
            "all in the run's world frame (that of trajectory.txt)."
        ),
    )
    p.add_argument("run_dir", metavar="RUN", help="output folder of `gassidy run` (or of the viewer)")
    p.add_argument("--out", required=True, metavar="DIR", help="export folder (created)")
    p.add_argument("--min-alpha", type=float, default=0.9,
                   help="rendered opacity a pixel needs to be surface (default 0.9; lower ones are holes)")
    p.add_argument("--max-step", type=float, default=0.05,
                   help="largest depth step between neighbouring pixels, as a fraction of the depth (default 0.05); "
                        "larger steps are occlusion edges and are not bridged")
    p.add_argument("--pixel-step", type=int, default=None,
                   help="use every N-th pixel of each render (default: 1 up to 160 px wide, then width/160)")
    p.add_argument("--every", type=int, default=1, help="mesh every K-th keyframe (default 1: all)")
    p.add_argument("--y-up", action="store_true",
                   help="turn everything 180 degrees about x (y up, as glTF viewers expect) instead of the run's "
                        "camera frame (y down)")
    p.add_argument("--intrinsics", default=None, metavar="FX,FY,CX,CY,W,H",
                   help="processing intrinsics, for run folders without camera.json that cannot reopen their dataset")
    p.add_argument("--data-root", default=None,
                   help="data root to reopen the run's dataset when camera.json is missing (default $GASSIDY_DATA)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from gassidy_core.run_export import export_run, parse_intrinsics

    intrinsics = parse_intrinsics(args.intrinsics) if args.intrinsics else None

    def progress(k: int, n: int) -> None:
        if not args.quiet:
            print(f"\rrendering keyframe {k}/{n}", end="\n" if k == n else "", file=sys.stderr, flush=True)

    result, _, _ = export_run(args.run_dir, args.out, intrinsics=intrinsics, data_root=args.data_root,
                              min_alpha=args.min_alpha, max_step=args.max_step, pixel_step=args.pixel_step,
                              every=args.every, y_up=args.y_up, progress=progress)
    dropped = ", ".join(map(str, result.excluded_ids)) or "none"
    print(f"mesh: {result.faces} faces, {result.vertices} vertices from {result.keyframes_used} of "
          f"{result.keyframes_in_run} keyframes; objects dropped (excluded in some frame): {dropped} "
          f"({result.gaussians_dropped} Gaussians); intrinsics from {result.intrinsics_from}")
    print("wrote " + ", ".join(result.files.values()))
    return 0
