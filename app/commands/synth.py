"""`gassidy synth OUT`: write a synthetic dynamic RGB-D sequence in the TUM layout."""
from __future__ import annotations

import sys
import time


def register(subparsers) -> None:
    from gassidy_core.data.synthetic.sequence import VARIANTS

    p = subparsers.add_parser(
        "synth",
        help="generate a synthetic dynamic RGB-D sequence (TUM layout, with masks and labels)",
        description="Render a textured room with people / objects moving and a hand-held Kinect-like camera; "
                    "writes rgb/, depth/, rgb.txt, depth.txt, groundtruth.txt, intrinsics.json, masks/, "
                    "labels.json and sequence.json into OUT.",
    )
    p.add_argument("out", help="output folder (created)")
    p.add_argument("--frames", type=int, default=None,
                   help="number of frames (default 300, or the whole --camera-path)")
    p.add_argument("--variant", choices=VARIANTS, default="walking")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--camera-path", default=None,
                   help="TUM trajectory file (timestamp tx ty tz qx qy qz qw) to replay, re-anchored in the room")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from gassidy_core.data.synthetic import SyntheticGenerator, write_sequence
    from gassidy_core.errors import GassidyError

    try:
        gen = SyntheticGenerator(args.variant, args.frames, args.width, args.height, args.seed,
                                 args.camera_path, args.fps)
        start = time.perf_counter()

        def progress(k: int, n: int) -> None:
            if not args.quiet and (k == n or k % 25 == 0):
                rate = k / max(time.perf_counter() - start, 1e-9)
                print(f"\rframe {k}/{n} ({rate:.1f} frames/s)", end="\n" if k == n else "", file=sys.stderr, flush=True)

        out = write_sequence(args.out, gen, progress=progress)
    except GassidyError as exc:
        print(f"gassidy synth: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"wrote {len(gen)} frames of '{args.variant}' (seed {args.seed}) to {out}")
    return 0
