"""`gassidy bench`: Gassidy and the static baseline over a suite of sequences, one report.

    gassidy bench --quick --out out/bench                 # synthetic, < 10 min on 2 cores
    gassidy bench --suite all --data-root /data --out out/bench_full
    gassidy bench --sequence synthetic/walking --frames 10 --set data.width=80 --set data.height=60 --out out/b

Each sequence runs twice (`gassidy run`, then `gassidy run --baseline`) as separate
processes, one after the other by default so that fps is measured on an otherwise idle
machine. Writes OUT/report.md and OUT/report.json (app/bench/report.py), OUT/plots/*.png
and RUNS/<seq>/<mode>/ (each run's own output folder; RUNS = --runs-dir, default
OUT/runs), plus RUNS/<seq>/groundtruth.txt, and the run's section of the results page
(docs/results.md, app/bench/results_page.py; see --results-page for when). Exit codes:
0 every run finished, 1 some run failed (the report says which and why) or the results
page could not be written, 2 bad arguments.
"""
from __future__ import annotations

import argparse
import shlex
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from app.bench.results_page import DEFAULT_PAGE
from app.bench.suites import QUICK, SUITE_NAMES, settings_for


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "bench",
        help="run Gassidy and the static baseline over a suite; write report.md / report.json with tables and plots",
        description=(
            "Run every present sequence of a suite with Gassidy and with the static baseline and write "
            "OUT/report.md + OUT/report.json: ATE RMSE / Std beside the paper's published numbers, PSNR / SSIM / "
            "LPIPS on all and static pixels, decision precision / recall (and, on real sequences, the decisions "
            "against moving / still labels made from the ground truth), fps and time per stage, the machine, the "
            "git commit and the config, trajectory and decision-timeline plots. Synthetic sequences are generated; "
            "TUM / BONN ones are used when found under the data root and skipped with the reason otherwise."),
    )
    p.add_argument("--suite", choices=SUITE_NAMES, default="synthetic",
                   help="synthetic (walking, moved_box, static; + crowd in the full run), tum (Table I), "
                        "bonn (Table II), all (those three), or real (the BONN crowd, crowd_420 and TUM fr1/rpy slices "
                        "in ../shared/data, every frame at the dataset's default config; point --data-root or "
                        "GASSIDY_DATA there) (default: synthetic)")
    p.add_argument("--quick", action="store_true",
                   help=f"{QUICK.frames} frames per sequence at 160x120 ({', '.join(QUICK.overrides)}); "
                        "sized to finish the synthetic suite in under 10 minutes on 2 idle cores")
    p.add_argument("--out", default="out/bench", metavar="DIR", help="report folder (default: out/bench)")
    p.add_argument("--sequence", dest="sequences", action="append", default=[], metavar="NAME",
                   help="run only this sequence (repeatable; any short name, e.g. synthetic/crowd)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="frames per sequence (default: --quick's, else 120 synthetic / all real)")
    p.add_argument("--config", default=None, metavar="FILE", help="config for every run (default: the dataset's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="extra config override for every run, applied after the suite's (repeatable)")
    p.add_argument("--data-root", default=None, metavar="DIR", help="where TUM / BONN folders are looked up "
                   "(default: $GASSIDY_DATA or ./data)")
    p.add_argument("--seg-model", default=None, metavar="FILE",
                   help="segmenter for real sequences without a masks/ folder (synthetic ones use ground truth)")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="runs at a time (default 1: fps then measures an otherwise idle machine)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="OMP_NUM_THREADS of each run (default: torch's own with --jobs 1, else cores / jobs)")
    p.add_argument("--runs-dir", default=None, metavar="DIR",
                   help="where the runs' own output folders go (default: OUT/runs); e.g. keep them out of a "
                        "committed report folder")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    page = p.add_mutually_exclusive_group()
    page.add_argument("--results-page", default=None, metavar="PATH",
                      help=f"replace this suite's section of the results page PATH (other suites' sections are "
                           f"kept; plots are copied to PATH's folder/<page name>/<section>/). Without it the "
                           f"default page {DEFAULT_PAGE} (relative to the working directory) is written only "
                           f"when the run is the suite as defined (no --sequence, --frames, --config or --set) "
                           f"and some sequence ran, so a trial run never replaces a suite's results; with "
                           f"PATH the page is always written and its section lists by which arguments the run "
                           f"departs from the suite's own")
    page.add_argument("--no-results-page", action="store_true", help="write no results page")
    p.set_defaults(func=run)
    return p


def _command_line(args: argparse.Namespace) -> str:
    """The canonical command that reproduces this bench."""
    parts = ["bench", "--suite", args.suite]
    if args.quick:
        parts.append("--quick")
    for s in args.sequences:
        parts += ["--sequence", s]
    if args.frames is not None:
        parts += ["--frames", str(args.frames)]
    if args.config:
        parts += ["--config", args.config]
    for kv in args.overrides:
        parts += ["--set", kv]
    if args.data_root:
        parts += ["--data-root", args.data_root]
    if args.seg_model:
        parts += ["--seg-model", args.seg_model]
    if args.jobs != 1:
        parts += ["--jobs", str(args.jobs)]
    if args.threads is not None:
        parts += ["--threads", str(args.threads)]
    if args.runs_dir:
        parts += ["--runs-dir", args.runs_dir]
    if args.no_plots:
        parts.append("--no-plots")
    if args.results_page:
        parts += ["--results-page", args.results_page]
    if args.no_results_page:
        parts.append("--no-results-page")
    return "gassidy " + shlex.join(parts + ["--out", args.out])


def _check_args(args: argparse.Namespace) -> None:
    from gassidy_core.config import load_config
    from gassidy_core.errors import GassidyError

    for name, v in (("--jobs", args.jobs), ("--threads", args.threads), ("--frames", args.frames)):
        if v is not None and v < 1:
            raise GassidyError(f"{name} must be >= 1, got {v}")
    # a bad --set would fail every run the same way: say so once, before any
    load_config(args.config, list(args.overrides))


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _progress(done: int, total: int, res) -> None:
    m = res.metrics or {}
    ate = (m.get("trajectory") or {}).get("ate_rmse_cm")
    fps = (m.get("speed") or {}).get("fps")
    what = f"ATE {ate:.2f} cm, {fps:.2f} fps" if res.ok and ate is not None and fps else (res.error or "done")
    _log(f"[{done}/{total}] {res.spec.source} {res.spec.tag}: {what} ({res.wall_s:.0f} s)")


def run(args: argparse.Namespace) -> int:
    from app.bench import plots
    from app.bench.machine import git_info, machine_info
    from app.bench.reference import reference_for
    from app.bench.report import build_report, run_record, write_report
    from app.bench.results_page import departures, section_id, write_results_page
    from app.bench.runs import RunSpec, default_threads, run_local
    from app.bench.suites import frames_for, select, slug
    from gassidy_core.errors import GassidyError
    from gassidy_core.slam.pipeline import dataset_kind

    _check_args(args)
    t_start = time.perf_counter()
    created = datetime.now(timezone.utc).isoformat(timespec="seconds")
    settings = settings_for(args.suite, args.quick)
    # paths as the user gave them (the runs share this process's working directory), so the
    # report's command lines stay copy-pasteable from the checkout rather than naming /home/...
    out = Path(args.out).expanduser()
    runs_dir = Path(args.runs_dir).expanduser() if args.runs_dir else out / "runs"
    sel = select(args.suite, args.data_root, only=args.sequences or None)
    for name, reason in sel.skipped:
        _log(f"gassidy bench: skipping {name}: {reason}")
    threads = args.threads if args.threads is not None else default_threads(args.jobs)
    data_root = str(Path(args.data_root).expanduser()) if args.data_root else None
    specs = []
    frames_for_name = {n: args.frames if args.frames is not None else frames_for(settings, n) for n in sel.present}
    for name in sel.present:
        frames = frames_for_name[name]
        for mode in ("gassidy", "baseline"):
            specs.append(RunSpec(
                source=name, out_dir=str(runs_dir / slug(name) / mode),
                overrides=tuple(settings.overrides) + tuple(args.overrides), baseline=mode == "baseline",
                frames=frames, config=args.config, data_root=data_root,
                seg_model=args.seg_model if not name.startswith("synthetic") else None,
                threads=threads, tag=mode))
    calibration = None
    if specs:
        _log(f"gassidy bench: {len(specs)} runs ({len(sel.present)} sequences x Gassidy + baseline), "
             f"{args.jobs} at a time; outputs in {runs_dir}")
        calibration = [_calibrate()]
    results = run_local(specs, jobs=args.jobs, progress=_progress)
    if calibration is not None:
        calibration.append(_calibrate())

    sequences = []
    for name in sel.present:
        by_mode = {r.spec.tag: r for r in results if r.spec.source == name}
        entry = {"sequence": name, "kind": dataset_kind(name), "reference": reference_for(name),
                 "runs": {m: run_record(r, out) for m, r in by_mode.items()}, "plots": {}}
        if not args.no_plots:
            entry["plots"], note = _plots(name, by_mode, out, runs_dir, plots)
            if note:
                entry["plot_note"] = note
        sequences.append(entry)

    machine = machine_info(_cfg_backend(args))
    departed = departures(sequences=args.sequences, frames=args.frames, config=args.config,
                          overrides=args.overrides)
    page, why_not = _results_page(args, departed, sequences)
    # the bench's own outputs (a committed report folder, the results page) do not make the checkout dirty
    outputs = [out, *([page, page.parent / page.stem] if page is not None else [])]
    report = build_report(
        command=_command_line(args), suite=args.suite,
        settings={"name": settings.name, "frames": args.frames if args.frames is not None else settings.frames,
                  "frames_by_sequence": {s["sequence"]: frames_for_name[s["sequence"]] for s in sequences},
                  "overrides": [*settings.overrides, *args.overrides], "config": args.config,
                  "jobs": args.jobs, "threads_per_run": threads, "departures": departed},
        machine=machine, git=git_info(outputs=outputs), skipped=sel.skipped, sequences=sequences, created=created,
        total_wall_s=time.perf_counter() - t_start, calibration_ms=calibration)
    md, js = write_report(report, out)
    failed = [r for r in results if not r.ok]
    page_failed = False
    if page is not None:
        try:
            written = write_results_page(report, out, page)
            _log(f"gassidy bench: results page {written} (its section {section_id(report)} rewritten)")
        except (GassidyError, OSError) as exc:
            _log(f"gassidy bench: results page {page} not written: {exc}")
            page_failed = True
    elif why_not:
        _log(f"gassidy bench: {why_not}")
    print(f"bench: {len(sel.present)} sequences, {len(results) - len(failed)} of {len(results)} runs finished, "
          f"{len(sel.skipped)} sequences skipped; report: {md} and {js}")
    return 1 if failed or page_failed else 0


def _results_page(args: argparse.Namespace, departed: list[str], sequences: list) -> tuple[Path | None, str | None]:
    """The results page to write (None: none) and, when the default one is left alone, why."""
    if args.no_results_page:
        return None, None
    if args.results_page:
        return Path(args.results_page).expanduser(), None
    if departed:
        return None, (f"results page {DEFAULT_PAGE} left as it is: this run departs from the suite's own "
                      f"({', '.join(departed)}); --results-page PATH writes one anyway")
    if not sequences:
        return None, f"results page {DEFAULT_PAGE} left as it is: no sequence ran"
    return Path(DEFAULT_PAGE), None


def _calibrate() -> float | None:
    """The machine's kernel speed now (ms; None where it cannot be timed: the report then
    says so, the bench goes on)."""
    from app.bench.machine import kernel_speed_ms

    try:
        return kernel_speed_ms()
    except Exception as exc:  # noqa: BLE001 - a calibration is context, never a reason to stop
        _log(f"gassidy bench: no kernel calibration ({type(exc).__name__}: {exc})")
        return None


def _cfg_backend(args: argparse.Namespace) -> str:
    from gassidy_core.config import load_config

    return load_config(args.config, list(args.overrides)).render.backend


def _plots(name: str, by_mode: dict, out: Path, runs_dir: Path, plots) -> tuple[dict, str | None]:
    """Trajectory and decision-timeline PNGs of one sequence, plus groundtruth.txt beside
    its runs (so `gassidy eval --gt ... --est .../trajectory.txt` re-checks the ATE)."""
    from app.bench.suites import slug
    from app.bench.truth import run_truth, write_tum_trajectory
    from gassidy_core.eval.trajectory import load_tum_trajectory
    from gassidy_core.slam.outputs import (
        CONFIG_FILE,
        DECISIONS_FILE,
        TRAJECTORY_FILE,
        read_decisions,
    )

    made: dict[str, str] = {}
    ran = {m: r for m, r in by_mode.items() if (Path(r.spec.out_dir) / CONFIG_FILE).is_file()}
    if not ran:
        return made, "no run wrote outputs"
    try:
        main = ran.get("gassidy") or next(iter(ran.values()))
        dec_file = Path(main.spec.out_dir) / DECISIONS_FILE
        decisions = read_decisions(dec_file).records if dec_file.is_file() else []
        truth = run_truth(main.spec, decisions)
        if truth.gt is not None:
            write_tum_trajectory(runs_dir / slug(name) / "groundtruth.txt", truth.gt)
        estimates = {}
        for mode, r in ran.items():
            try:
                estimates[mode] = load_tum_trajectory(Path(r.spec.out_dir) / TRAJECTORY_FILE)
            except Exception:  # noqa: BLE001 - a run with no pose line has nothing to draw
                continue
        traj_png = plots.trajectory_top_view(out / "plots" / f"{slug(name)}_trajectory.png", truth.gt, estimates,
                                             f"{name}: top view")
        made["trajectory"] = str(traj_png.relative_to(out))
        if "gassidy" in ran and decisions:
            dec_png = plots.decision_timeline(out / "plots" / f"{slug(name)}_decisions.png", decisions,
                                              f"{name}: Gassidy decisions per object", truth.moving)
            if dec_png is not None:
                made["decisions"] = str(dec_png.relative_to(out))
    except Exception as exc:  # noqa: BLE001 - the tables matter more than the pictures
        return made, f"plots failed: {type(exc).__name__}: {exc}"
    return made, None
