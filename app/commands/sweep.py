"""`gassidy sweep`: a grid of config values over one or more sequences, one table.

    gassidy sweep --dataset synthetic/walking --grid theta=0.99,0.999,0.9999 \\
        --grid tracking.coarse_iters=20,40 --frames 30 --set data.width=160 --set data.height=120 --out out/sw
    gassidy sweep --dataset synthetic/walking --dataset synthetic/moved_box --grid theta=0.99,0.999 \\
        --engine ray --address auto --out /shared/sweeps/theta

Every point of every sequence is one independent `gassidy run` process
(app/bench/runs.py): ``--engine local`` runs up to ``--jobs`` (default: the usable cores)
at a time on this machine, each with ``cores / jobs`` threads; ``--engine ray`` submits
the same runs as Ray tasks (``pip install -e '.[ray]'``; ``--address`` joins an existing
cluster, none starts a local Ray instance). A failing point is recorded with its error
and does not stop the others. Writes OUT/sweep.md, OUT/sweep.json and
OUT/points/<NN_sequence>/pNNN/ (each run's outputs). Exit codes: 0 every point
finished, 1 some failed, 2 bad arguments (an unknown grid key is refused before any run).
"""
from __future__ import annotations

import argparse
import shlex
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from app.bench.grid import ALIASES
from app.bench.runs import ENGINES


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "sweep",
        help="run a grid of config values (also over several sequences) and tabulate ATE / precision / recall / fps",
        description=(
            "Run `gassidy run` once per grid point and sequence, as independent processes, and write OUT/sweep.md "
            "and OUT/sweep.json. Grid keys are config keys (section.key) or the aliases "
            + ", ".join(f"{a} = {k}" for a, k in ALIASES.items()) + "."),
    )
    p.add_argument("--dataset", dest="datasets", action="append", default=[], metavar="NAME",
                   help="a short name (repeatable): synthetic/walking, tum/walk_xyz, ...")
    p.add_argument("--path", dest="paths", action="append", default=[], metavar="DIR",
                   help="a sequence folder (repeatable)")
    p.add_argument("--grid", dest="grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="a grid axis (repeatable; the points are the cartesian product), e.g. theta=0.99,0.999")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every point (repeatable)")
    p.add_argument("--config", default=None, metavar="FILE", help="config for every run (default: the dataset's)")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="frames per run")
    p.add_argument("--baseline", action="store_true", help="sweep the static baseline instead of Gassidy")
    p.add_argument("--data-root", default=None, metavar="DIR", help="where short names are looked up")
    p.add_argument("--seg-model", default=None, metavar="FILE", help="segmenter for sequences without masks")
    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="local: a process pool on this machine (default); ray: Ray tasks")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster address (e.g. auto, ray://head:10001); default: start a local Ray instance")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="local engine: runs at a time (default: the usable cores)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="OMP_NUM_THREADS of every run (default: cores / jobs; Ray: 1); results depend on it in "
                        "the last digits, so compare points run with the same value")
    p.add_argument("--timeout", type=float, default=None, metavar="S", help="give up on a run after S seconds")
    p.add_argument("--out", required=True, metavar="DIR", help="sweep folder (created)")
    p.set_defaults(func=run)
    return p


def _command_line(args: argparse.Namespace) -> str:
    parts = ["sweep"]
    for d in args.datasets:
        parts += ["--dataset", d]
    for d in args.paths:
        parts += ["--path", d]
    for g in args.grid:
        parts += ["--grid", g]
    for kv in args.overrides:
        parts += ["--set", kv]
    for flag, v in (("--config", args.config), ("--frames", args.frames), ("--data-root", args.data_root),
                    ("--seg-model", args.seg_model), ("--address", args.address), ("--jobs", args.jobs),
                    ("--threads", args.threads), ("--timeout", args.timeout)):
        if v is not None:
            parts += [flag, str(v)]
    if args.baseline:
        parts.append("--baseline")
    if args.engine != "local":
        parts += ["--engine", args.engine]
    return "gassidy " + shlex.join(parts + ["--out", args.out])


def run(args: argparse.Namespace) -> int:
    from app.bench.grid import check_keys, expand, parse_axis, point_label, point_row, write_sweep
    from app.bench.machine import git_info, machine_info
    from app.bench.runs import RunSpec, default_threads, ray_unavailable_reason, run_local, run_ray, usable_cores
    from app.bench.suites import slug
    from gassidy_core.errors import GassidyError

    sources = [(d, False) for d in args.datasets] + [(str(Path(p).expanduser().absolute()), True) for p in args.paths]
    if not sources:
        raise GassidyError("give at least one sequence: --dataset NAME or --path DIR (repeatable)")
    for name, v in (("--jobs", args.jobs), ("--threads", args.threads), ("--frames", args.frames)):
        if v is not None and v < 1:
            raise GassidyError(f"{name} must be >= 1, got {v}")
    if args.engine == "ray" and ray_unavailable_reason():
        raise GassidyError(f"--engine ray: {ray_unavailable_reason()}")
    if args.address and args.engine != "ray":
        raise GassidyError("--address is for --engine ray")
    axes = [parse_axis(g) for g in args.grid]
    check_keys(axes)
    points = expand(axes)
    jobs = args.jobs or usable_cores()
    if args.engine == "ray":
        threads = args.threads or 1
    else:
        threads = args.threads if args.threads is not None else default_threads(jobs)
    out = Path(args.out).expanduser().absolute()
    data_root = str(Path(args.data_root).expanduser().absolute()) if args.data_root else None

    specs, where = [], []
    for j, (source, is_path) in enumerate(sources):
        # numbered, so two folders with the same name do not share one
        seq_dir = out / "points" / f"{j:02d}_{slug(Path(source).name if is_path else source)}"
        for i, point in enumerate(points):
            specs.append(RunSpec(
                source=source, is_path=is_path, out_dir=str(seq_dir / f"p{i:03d}"),
                overrides=tuple(args.overrides) + tuple(f"{k}={v}" for k, v in point), baseline=args.baseline,
                frames=args.frames, config=args.config, data_root=data_root, seg_model=args.seg_model,
                threads=threads, tag=point_label(point)))
            where.append((source, point))
    print(f"gassidy sweep: {len(points)} points x {len(sources)} sequences = {len(specs)} runs, engine "
          f"{args.engine}" + (f", {jobs} at a time" if args.engine == "local" else ""), file=sys.stderr, flush=True)

    def progress(done: int, total: int, res) -> None:
        status = "ok" if res.ok else f"failed: {res.error}"
        print(f"[{done}/{total}] {res.spec.source} {res.spec.tag}: {status} ({res.wall_s:.0f} s)",
              file=sys.stderr, flush=True)

    created = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    if args.engine == "ray":
        results = run_ray(specs, args.address, progress=progress, timeout_s=args.timeout)
    else:
        results = run_local(specs, jobs=jobs, progress=progress, timeout_s=args.timeout)
    doc = {
        "schema": "gassidy-sweep/1", "created": created, "command": _command_line(args),
        "engine": args.engine, "address": args.address, "jobs": jobs if args.engine == "local" else None,
        "threads_per_run": threads,
        "grid": [{"key": a.key, "given_as": a.given_as, "values": list(a.values)} for a in axes],
        "overrides": list(args.overrides), "frames": args.frames, "baseline": args.baseline, "config": args.config,
        "machine": machine_info(), "git": git_info(),
        "points": [point_row(seq, point, r, out) for (seq, point), r in zip(where, results)],
        "total_wall_s": time.perf_counter() - t0,
    }
    md, js = write_sweep(doc, out)
    failed = sum(not r.ok for r in results)
    print(f"sweep: {len(results) - failed} of {len(results)} points finished; tables: {md} and {js}")
    return 1 if failed else 0
