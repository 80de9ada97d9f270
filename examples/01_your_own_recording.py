"""Run Gassidy on a recording of your own, in the TUM RGB-D layout, with your camera.

What it shows: how to point Gassidy at a folder of your own, how to give it your camera's
intrinsics (an ``intrinsics.json`` beside ``rgb.txt``) and depth scale (the config key
``data.depth_scale``, like any ``--set``), where the objects come from, and the matching
``gassidy run`` command line.

Your folder, as a Kinect / RealSense recording converted to the TUM layout would be:

    my_recording/
      rgb.txt  depth.txt      # "timestamp rgb/<t>.png" / "timestamp depth/<t>.png", '#' comments
      rgb/  depth/            # 8-bit colour PNGs; 16-bit depth PNGs, 0 = no depth
      groundtruth.txt         # optional: "timestamp tx ty tz qx qy qz qw" -> ATE is reported
      masks/                  # optional: 16-bit instance-id PNG per rgb frame + instances.json
      intrinsics.json         # written by this script from --intrinsics when it is missing

    python examples/01_your_own_recording.py my_recording --intrinsics 615.0,615.0,320.0,240.0,640,480 \\
        --depth-scale 1000 --out runs/mine           # a RealSense: depth in millimetres

Without a folder it first writes a small synthetic sequence into a temporary folder with
the project's writer (what ``gassidy synth`` does), removes what a camera would not give
you (intrinsics.json, the generator's labels.json and sequence.json), and then treats it
as your recording, with the camera's intrinsics passed as above:

    python examples/01_your_own_recording.py                        # 20 frames, 320x240 -> 160x120
    python examples/01_your_own_recording.py --frames 6 --width 64 --height 48 --fast

Objects: the folder's own ``masks/`` when it has one (resized to the processing size);
else ``--masks DIR`` or ``--seg-model FILE`` (a YOLO-seg .tflite / .pt); else the default
segmenter looks for a model (docs/usage.md, "Instance masks") and, finding none, the run
goes on without objects and says so.
"""
from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
import tempfile
from pathlib import Path

from gassidy_core.config import load_config
from gassidy_core.data.synthetic import SyntheticGenerator, write_sequence
from gassidy_core.errors import GassidyError
from gassidy_core.slam.pipeline import dataset_from_config, default_segmenter, run_sequence

#: The arguments tests/test_examples.py runs this example with.
TEST_ARGS = ["--frames", "6", "--width", "64", "--height", "48", "--fast"]

#: --fast: a handful of tracking and mapping iterations per frame (quick, rough).
FAST_SETS = ["tracking.coarse_iters=5", "tracking.fine_max_iters=5", "mapping.init_iters=10", "mapping.iters=5"]


def make_demo_recording(folder: Path, frames: int, width: int, height: int) -> str:
    """Write a synthetic walking sequence as if it were a camera's recording; returns its
    camera as the --intrinsics text a user would type."""
    gen = SyntheticGenerator("walking", frames, width, height, seed=0)
    write_sequence(folder, gen)
    for name in ("intrinsics.json", "labels.json", "sequence.json"):  # not from a camera
        (folder / name).unlink()
    k = gen.intrinsics
    return f"{k.fx:.3f},{k.fy:.3f},{k.cx:.3f},{k.cy:.3f},{k.width},{k.height}"


def camera(text: str) -> tuple[float, ...]:
    """--intrinsics ``fx,fy,cx,cy,width,height`` (of the raw images) -> six numbers."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 6:
        raise argparse.ArgumentTypeError(f"expected fx,fy,cx,cy,width,height (six numbers), got {text!r}")
    return values


def write_intrinsics(folder: Path, values: tuple[float, ...]) -> Path:
    """The camera -> folder/intrinsics.json, the file the TUM loader reads first. A file
    already there is kept: the folder's own calibration wins."""
    path = folder / "intrinsics.json"
    if path.exists():
        print(f"{path} is already there; --intrinsics is not used")
        return path
    fx, fy, cx, cy, w, h = values
    # Optional keys: "distortion": [k1, k2, p1, p2, k3] (OpenCV; frames are then
    # undistorted on load) and "depth_scale" (here the config's data.depth_scale is used).
    path.write_text(json.dumps({"fx": fx, "fy": fy, "cx": cx, "cy": cy, "width": int(w), "height": int(h)}) + "\n")
    print(f"wrote {path}")
    return path


def main() -> int:
    p = argparse.ArgumentParser(description="Run Gassidy on an own RGB-D recording in TUM layout.")
    p.add_argument("recording", nargs="?", default=None,
                   help="the recording folder (default: a synthetic one written to a temporary folder)")
    p.add_argument("--intrinsics", metavar="FX,FY,CX,CY,W,H", type=camera, default=None,
                   help="the camera of the raw images; written to RECORDING/intrinsics.json when it has none")
    p.add_argument("--depth-scale", type=float, default=None,
                   help="depth PNG units per metre (TUM / Kinect: 5000, RealSense: 1000; default: "
                        "intrinsics.json's depth_scale, else 5000)")
    p.add_argument("--masks", default=None, help="a mask folder (default: RECORDING/masks when there is one)")
    p.add_argument("--seg-model", default=None, help="a YOLO-seg model file, or none (default: auto)")
    p.add_argument("--frames", type=int, default=20, help="frames to process (default 20; 0 = all)")
    p.add_argument("--width", type=int, default=160, help="processing width (default 160; 0 = native)")
    p.add_argument("--height", type=int, default=120, help="processing height (default 120; 0 = native)")
    p.add_argument("--fast", action="store_true", help="few iterations per frame: quick, less accurate")
    p.add_argument("--out", default=None, help="output folder (default: a new temporary folder)")
    args = p.parse_args()
    # Gassidy's notes (where the objects come from, dropped frames) on stderr, as the CLI shows them.
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("gassidy").setLevel(logging.INFO)

    work = Path(tempfile.mkdtemp(prefix="gassidy_example_01_")) if args.recording is None or not args.out else None
    if args.recording is None:
        folder = work / "my_recording"
        # Written at twice the processing size, as a camera's images are larger than what
        # Gassidy processes: the loader scales images, intrinsics and masks down.
        typed = make_demo_recording(folder, args.frames or 20, 2 * (args.width or 160), 2 * (args.height or 120))
        print(f"demo recording written to {folder} (camera: --intrinsics {typed})")
        args.intrinsics = camera(typed)
    else:
        folder = Path(args.recording).expanduser()
    out = Path(args.out) if args.out else work / "run"

    # Your camera: intrinsics.json beside rgb.txt. (Without one, only folders named like
    # TUM's freiburg1/2/3 or BONN's sequences open, with their published calibration.)
    if args.intrinsics and ((folder / "rgb.txt").is_file() or (folder / "associations.txt").is_file()):
        write_intrinsics(folder, args.intrinsics)

    # The config: configs/tum.yaml (the settings for TUM-layout sequences) plus overrides.
    # The depth scale is a config key like any other: --set data.depth_scale=1000 on the
    # command line. Left at its default, the scale in intrinsics.json stands.
    overrides = [f"data.max_frames={args.frames}", f"data.width={args.width}", f"data.height={args.height}"]
    if args.depth_scale is not None:
        overrides.append(f"data.depth_scale={args.depth_scale}")
    if args.fast:
        overrides += FAST_SETS
    # Bad input (a missing folder or rgb.txt, a camera the loader cannot find, a bad key or
    # value) raises GassidyError with a message naming the file or key, as the CLI prints it.
    try:
        cfg = load_config("tum", overrides)
        dataset = dataset_from_config(folder, cfg, is_path=True)
        k = dataset.intrinsics
        print(f"{len(dataset)} frames, processed at {k.width}x{k.height} (fx {k.fx:.1f}, fy {k.fy:.1f}), "
              f"ground truth: {'yes' if dataset.gt_trajectory() is not None else 'no'}")
        segmenter = default_segmenter(dataset, masks=args.masks, seg_model=args.seg_model)
        summary = run_sequence(dataset, segmenter, cfg, out, progress=False)
    except GassidyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    traj = summary.metrics["trajectory"]
    if traj.get("ate_rmse_cm") is not None:
        print(f"ATE RMSE {traj['ate_rmse_cm']:.2f} cm over {traj['pairs']} poses")
    else:
        print("ATE: not available (no groundtruth.txt)")
    for name, c in summary.metrics.get("exclusion_by_class", {}).items():
        print(f"  {name}: excluded in {c['excluded']} of {c['pairs']} (frame, object) pairs")
    print(f"outputs in {out}: " + ", ".join(sorted(f.name for f in out.iterdir())))

    # The same run from the shell (intrinsics.json is now in the folder):
    cmd = ["gassidy", "run", "--path", str(folder), "--out", str(out)]
    cmd += [a for kv in overrides for a in ("--set", kv)]
    print("from the shell: " + shlex.join(cmd))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
