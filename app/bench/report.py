"""report.json and report.md of a `gassidy bench`.

Every number comes from a run's metrics.json (copied, never recomputed), so the report
and `gassidy run` with the printed command line agree by construction. report.json holds
them without the per-frame lists (those stay in each run's metrics.json, linked by path).

report.json, top level: ``schema``, ``created``, ``command``, ``suite``, ``settings``
(frames, overrides, departures: the arguments by which the run differs from the suite's
own), ``machine``, ``git``, ``calibration_ms`` ([before, after] the runs, the kernel
speed of :func:`app.bench.machine.kernel_speed_ms`; None when nothing ran), ``skipped``
[{sequence, reason}],
``sequences`` [{sequence, kind, reference, plots, runs: {gassidy, baseline}}] where each
run is {command, out_dir, ok, error, returncode, wall_s, frames, trajectory, images,
decisions, motion_labels, speed, flags, config}, and ``total_wall_s``. ``motion_labels``: the
run's decisions scored against moving / still labels made from the ground truth
(:mod:`gassidy_core.eval.motion_scores`), or the string saying why there are none; the
real sequences' table shows its figures beside the ATE.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

if TYPE_CHECKING:  # pragma: no cover - the bench command imports this module to build its --help: no torch
    from app.bench.runs import RunResult

__all__ = ["SCHEMA", "MODES", "run_record", "build_report", "write_report", "render_markdown", "fmt_number",
           "git_text", "machine_text", "software_text", "calibration_text"]

SCHEMA = "gassidy-bench/1"
MODES = ("gassidy", "baseline")
STAGES = ("coarse", "gmm", "fine", "mapping", "segmentation", "data_wait", "total")


def _without_per_frame(d: Any) -> Any:
    """A metrics block without its per-frame list (None and notes as they are)."""
    if not isinstance(d, Mapping):
        return d
    return {k: v for k, v in d.items() if k != "per_frame"}


def _rel(path: str | Path, base: Path) -> str:
    """``path`` relative to the report folder (what a link in report.md needs)."""
    return os.path.relpath(Path(path).resolve(), base.resolve())


def run_record(result: RunResult, base: Path) -> dict[str, Any]:
    """One run as report.json holds it (paths relative to the report's folder)."""
    import yaml

    from gassidy_core.slam.outputs import CONFIG_FILE

    m = result.metrics or {}
    cfg_file = Path(result.spec.out_dir) / CONFIG_FILE
    config = None
    if cfg_file.is_file():
        text = cfg_file.read_text()
        config = yaml.safe_load(text)
    return {
        "command": result.spec.command_line(),
        "out_dir": _rel(result.spec.out_dir, base),
        "ok": result.ok,
        "error": result.error,
        "returncode": result.returncode,
        "wall_s": result.wall_s,
        "frames": m.get("frames"),
        "trajectory": m.get("trajectory"),
        "images": _without_per_frame(m.get("images")),
        "decisions": _without_per_frame(m.get("decisions")),
        "decisions_note": m.get("decisions_note"),
        "motion_labels": _without_per_frame(m.get("motion_labels")),
        "speed": m.get("speed"),
        "flags": m.get("flags"),
        "config": config,
    }


def build_report(*, command: str, suite: str, settings: Mapping[str, Any], machine: Mapping[str, Any],
                 git: Mapping[str, Any], skipped: Sequence[tuple[str, str]], sequences: Sequence[Mapping[str, Any]],
                 created: str, total_wall_s: float,
                 calibration_ms: Sequence[float | None] | None = None) -> dict[str, Any]:
    """``sequences``: [{sequence, kind, reference, plots, runs: {mode: run_record}}];
    ``calibration_ms``: :func:`app.bench.machine.kernel_speed_ms` before and after the runs
    (None: not measured, e.g. nothing ran)."""
    return {
        "schema": SCHEMA,
        "created": created,
        "command": command,
        "suite": suite,
        "settings": dict(settings),
        "machine": dict(machine),
        "git": dict(git),
        "calibration_ms": None if calibration_ms is None else list(calibration_ms),
        "skipped": [{"sequence": s, "reason": r} for s, r in skipped],
        "sequences": list(sequences),
        "total_wall_s": total_wall_s,
    }


def write_json_and_markdown(doc: Mapping[str, Any], out_dir: str | Path, stem: str,
                            render: Callable[[Mapping[str, Any]], str]) -> tuple[Path, Path]:
    """OUT/<stem>.json (strict JSON, replaced atomically) and OUT/<stem>.md (``render(doc)``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    js, md = out / f"{stem}.json", out / f"{stem}.md"
    tmp = js.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    tmp.replace(js)
    md.write_text(render(doc))
    return md, js


def write_report(report: Mapping[str, Any], out_dir: str | Path) -> tuple[Path, Path]:
    return write_json_and_markdown(report, out_dir, "report", render_markdown)


# ----------------------------------------------------------------------------- markdown


def fmt_number(v: Any, digits: int = 2) -> str:
    """A table cell: the number with ``digits`` decimals, or a dash for a missing one."""
    return "—" if v is None else f"{float(v):.{digits}f}"



def _get(d: Mapping[str, Any] | None, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, Mapping):
            return None
        d = d.get(k)
    return d


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], right_from: int = 1) -> list[str]:
    align = ["---" if i < right_from else "---:" for i in range(len(header))]
    return ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |",
            *("| " + " | ".join(r) + " |" for r in rows)]


def _ref_ate(seq: Mapping[str, Any], method: str) -> str:
    r = _get(seq, "reference", "ate", method)
    return "—" if r is None else f"{r['ate_rmse_cm']:.1f} / {r['ate_std_cm']:.1f}"


def _tracking_table(seqs: Sequence[Mapping[str, Any]]) -> list[str]:
    rows = []
    for s in seqs:
        g, b = s["runs"].get("gassidy"), s["runs"].get("baseline")
        rows.append([f"`{s['sequence']}`", str(_get(g, "frames") or "—"),
                     fmt_number(_get(g, "trajectory", "ate_rmse_cm")), fmt_number(_get(g, "trajectory", "ate_std_cm")),
                     fmt_number(_get(b, "trajectory", "ate_rmse_cm")), fmt_number(_get(b, "trajectory", "ate_std_cm")),
                     _ref_ate(s, "gassidy"), _ref_ate(s, "gs_slam"), _others(s)])
    return _table(["sequence", "frames", "Gassidy ATE RMSE", "Gassidy Std", "baseline ATE RMSE", "baseline Std",
                   "paper Gassidy RMSE / Std", "paper GS-SLAM RMSE / Std", "others, published RMSE"], rows)


def _others(seq: Mapping[str, Any]) -> str:
    others = _get(seq, "reference", "others_ate_cm") or {}
    return ", ".join(f"{name} {value:.1f}" for name, value in others.items()) or "—"


def _map_table(seqs: Sequence[Mapping[str, Any]]) -> list[str]:
    rows = []
    for s in seqs:
        ref = _get(s, "reference", "map", "gassidy")
        ref_txt = "—" if ref is None else f"{ref['psnr_db']:.1f} / {ref['ssim']:.3f} / {ref['lpips']:.3f}"
        for mode in MODES:
            im = _get(s["runs"].get(mode), "images")
            ghosts = _get(im, "ghost_fraction")
            rows.append([f"`{s['sequence']}`", mode, fmt_number(_get(im, "psnr_db")), fmt_number(_get(im, "psnr_static_db")),
                         fmt_number(_get(im, "psnr_static_depth_db")),
                         fmt_number(_get(im, "psnr_static_depth_without_exposure_db")),
                         f"{fmt_number(_get(im, 'psnr_static_depth_db_keyframes'))} / "
                         f"{fmt_number(_get(im, 'psnr_static_depth_db_other_frames'))}",
                         fmt_number(_get(im, "ssim"), 3), fmt_number(_get(im, "ssim_static"), 3), fmt_number(_get(im, "lpips"), 3),
                         fmt_number(100 * ghosts if ghosts is not None else None, 2),
                         str(_get(im, "frames") or "—"), ref_txt if mode == "gassidy" else ""])
    return _table(["sequence", "mode", "PSNR dB (all)", "PSNR dB (static)", "PSNR dB (static, with depth)",
                   "PSNR dB (static, with depth, the map's own colour)",
                   "PSNR dB (static, with depth): keyframes / other frames",
                   "SSIM (all)", "SSIM (static)", "LPIPS", "ghost pixels %",
                   "frames scored", "paper Gassidy PSNR / SSIM / LPIPS"], rows, right_from=2)


def _decision_table(seqs: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[str]]:
    rows, notes = [], []
    for s in seqs:
        d = _get(s["runs"].get("gassidy"), "decisions")
        if d is None:
            note = _get(s["runs"].get("gassidy"), "decisions_note") or "no decisions"
            notes.append(f"`{s['sequence']}`: {note}.")
            continue
        objs = "; ".join(f"{oid} {o['class']}: moving {o['frames_moving']}, excluded {o['frames_excluded']} "
                         f"({o['frames_excluded_while_moving']} while moving)"
                         for oid, o in (d.get("objects") or {}).items())
        rows.append([f"`{s['sequence']}`", str(d["frames"]), fmt_number(d.get("precision")), fmt_number(d.get("recall")),
                     f"{d['true_positives']} / {d['false_positives']} / {d['false_negatives']}", objs or "—"])
    table = _table(["sequence", "labelled frames", "precision", "recall", "TP / FP / FN",
                    "per object: frames moving, excluded (while moving)"], rows) if rows else []
    return table, notes


def _percent(share: Any) -> str:
    return fmt_number(None if share is None else 100 * share, 1)


def _real_table(seqs: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[str]]:
    """Per real sequence: ATE of both modes beside Gassidy's decisions scored against the
    moving / still labels made from the ground truth (each run's ``motion_labels``)."""
    rows, notes = [], []
    for s in seqs:
        g, b = s["runs"].get("gassidy"), s["runs"].get("baseline")
        ml = _get(g, "motion_labels")
        if not isinstance(ml, Mapping):
            notes.append(f"`{s['sequence']}`: {ml or 'no motion_labels in its metrics.json'}.")
            ml = {}
        mp, sp, fu = ml.get("moving_people") or {}, ml.get("standing_people") or {}, ml.get("furniture") or {}
        counts = ml.get("counts") or {}
        person = _get(ml, "ids", "person") or {}
        rows.append([
            f"`{s['sequence']}`", str(_get(g, "frames") or "—"),
            fmt_number(_get(g, "trajectory", "ate_rmse_cm")), fmt_number(_get(b, "trajectory", "ate_rmse_cm")),
            f"{_percent(mp.get('share_excluded'))} ({mp.get('pairs', '—')})",
            f"{_percent(sp.get('share_used'))} ({sp.get('pairs', '—')})",
            f"{_percent(fu.get('share_excluded'))} ({fu.get('pairs', '—')})",
            f"{fmt_number(ml.get('ids_per_person'))} ({person.get('ids', '—')} / {person.get('max_in_one_frame', '—')})",
            f"{counts.get('labelled', '—')} / {counts.get('pairs', '—')}",
        ])
    table = _table(["sequence", "frames", "Gassidy ATE RMSE", "baseline ATE RMSE", "moving people excluded % (pairs)",
                    "standing people used % (pairs)", "furniture excluded % (pairs)",
                    "ids per person (ids / most in a frame)", "labelled / all pairs"], rows)
    return table, notes


def _speed_table(seqs: Sequence[Mapping[str, Any]]) -> list[str]:
    seen = {k for s in seqs for run in s["runs"].values() for k in (_get(run, "speed", "stages_ms") or {})}
    # the usual stages first, in pipeline order; any other stage a newer core reports after them
    stages = [k for k in STAGES if k in seen] + sorted(seen - set(STAGES))
    rows = []
    for s in seqs:
        for mode in MODES:
            sp = _get(s["runs"].get(mode), "speed") or {}
            st = sp.get("stages_ms") or {}
            cells = []
            for k in stages:
                v = st.get(k)
                cells.append("—" if v is None else f"{v['mean_ms']:.0f} ({v['frames']})")
            rows.append([f"`{s['sequence']}`", mode, fmt_number(sp.get("fps"), 3), fmt_number(sp.get("wall_s"), 1), *cells])
    return _table(["sequence", "mode", "fps", "loop s", *(f"{k} ms" for k in stages)], rows, right_from=2)


def git_text(g: Mapping[str, Any]) -> str:
    """The commit and whether the checkout was clean: "`<sha>` (clean tree)", "`<sha>` (dirty
    tree: uncommitted changes to a, b)", or "unknown" with git_info's note."""
    commit = g.get("commit")
    if not commit:
        return "unknown" + (f" ({g['note']})" if g.get("note") else "")
    changed = list(g.get("changed") or [])
    if g.get("dirty"):
        files = ", ".join(changed[:8]) + (" …" if len(changed) > 8 else "")
        return f"`{commit}` (dirty tree: uncommitted changes to {files})"
    return f"`{commit}`" + (" (clean tree)" if g.get("dirty") is False else "")


def machine_text(m: Mapping[str, Any]) -> str:
    """CPU (vector extensions), cores, memory and OS on one line."""
    return (f"{m.get('cpu')} ({', '.join(m.get('cpu_flags') or []) or 'no AVX2'}), "
            f"{m.get('usable_cores')} usable of {m.get('logical_cores')} logical cores, {m.get('memory_gb')} GB; "
            f"{m.get('os')}")


def software_text(m: Mapping[str, Any]) -> str:
    """torch, its threads, CUDA, Python and the renderer backend."""
    return (f"torch {m.get('torch')} ({m.get('torch_threads')} threads; CUDA: {m.get('cuda') or 'none'}), "
            f"Python {m.get('python')}, renderer backend: `{m.get('render_backend')}`")


def calibration_text(cal: Any) -> str:
    """report.json's ``calibration_ms`` [before, after] as a sentence."""
    if not isinstance(cal, Sequence) or isinstance(cal, str) or not cal:
        return "not measured (no run)"
    before, after = (list(cal) + [None, None])[:2]
    if before is None and after is None:
        return "none (the C++ kernel is not built on this machine)"
    return (f"{fmt_number(before, 1)} ms before the runs, {fmt_number(after, 1)} ms after (median ms of one "
            "tracking-style kernel iteration on a fixed 13k-Gaussian scene at 160x120 on 2 threads, "
            "`app.bench.machine.kernel_speed_ms`; lower is faster: fps compare only between runs of similar "
            "calibration)")


def _machine_lines(r: Mapping[str, Any]) -> list[str]:
    m, g = r["machine"], r["git"]
    threads = r["settings"].get("threads_per_run")
    lines = [
        f"- machine: {machine_text(m)}",
        f"- {software_text(m)}; threads per run: {threads or 'torch default'}; runs in parallel: "
        f"{r['settings'].get('jobs', 1)}",
        f"- git commit: {git_text(g)}",
    ]
    if "calibration_ms" in r:
        lines.append(f"- kernel calibration: {calibration_text(r['calibration_ms'])}")
    lines.append(f"- created {r['created']}; total wall time {r['total_wall_s']:.0f} s")
    return lines


def _frames_text(st: Mapping[str, Any]) -> str:
    if st.get("frames") is not None:
        return f"`--frames {st['frames']}`"
    per = st.get("frames_by_sequence") or {}
    parts = sorted({f"`--frames {v}` ({k.split('/')[0]})" if v is not None else f"all frames ({k.split('/')[0]})"
                    for k, v in per.items()})
    return ", ".join(parts) or "all frames"


def render_markdown(r: Mapping[str, Any]) -> str:
    seqs = [s for s in r["sequences"]]
    st = r["settings"]
    lines = [f"# Gassidy benchmark report ({r['suite']} suite, {st.get('name', '')})", "",
             "Reproduce with:", "", "```", r["command"], "```", ""]
    lines += _machine_lines(r)
    lines += ["", "## Config", "",
              f"Each run: the dataset's config (`configs/<synthetic|tum|bonn>.yaml`), {_frames_text(st)} and "
              + (", ".join(f"`--set {o}`" for o in st.get("overrides", [])) or "no overrides")
              + "; the baseline adds `--baseline` (`slam.dynamic=false`). The resolved config of every run is "
                "its `config.yaml` (and `config` in report.json). The exact commands:", ""]
    for s in seqs:
        for mode in MODES:
            run = s["runs"].get(mode)
            if run:
                lines.append(f"- `{run['command']}`")
    if r["skipped"]:
        lines += ["", "## Skipped", ""]
        lines += [f"- `{k['sequence']}`: {k['reason']}" for k in r["skipped"]]
    failed = [(s["sequence"], m, run) for s in seqs for m, run in s["runs"].items() if run and not run["ok"]]
    if failed:
        lines += ["", "## Failed runs", ""]
        lines += [f"- `{name}` {mode}: {run['error']} (exit {run['returncode']})" for name, mode, run in failed]

    lines += ["", "## Tracking (as the paper's Tables I-II)", "",
              "ATE in cm over all processed frames after SE(3) Umeyama alignment, pairs within 0.02 s. The paper's "
              "columns are its published numbers (whole sequences at 640x480), for reference only: a bench run on "
              "fewer frames or at a lower resolution is a different experiment.", ""]
    lines += _tracking_table(seqs)
    lines += ["", "## Map quality (as the paper's Table III)", "",
              "Rendered vs input every 5th frame, over all pixels and over static pixels (pixels of no object that "
              "moves in that frame by the ground truth, else of no excluded object). Paper: BONN only, SSIM and "
              "LPIPS as fractions."]
    notes = sorted({_get(run, "images", "lpips_note") for s in seqs for run in s["runs"].values()
                    if run and _get(run, "images", "lpips") is None and _get(run, "images", "lpips_note")})
    if notes:
        lines.append("LPIPS: " + "; ".join(notes) + ".")
    lines.append("")
    lines += _map_table(seqs)
    table, dnotes = _decision_table(seqs)
    lines += ["", "## Dynamic-object decisions (Gassidy)", "",
              "Per frame, the excluded ids against the ids that moved (ground-truth labels), ids in view only; "
              "precision and recall micro-averaged over frames.", ""]
    lines += table
    if dnotes:
        lines += ["", *(f"- {n}" for n in dnotes)]
    real = [s for s in seqs if s.get("kind") != "synthetic"]
    if real:
        rtable, rnotes = _real_table(real)
        lines += ["", "## Real sequences: decisions against motion from the ground truth", "",
                  "Each (frame, object) of Gassidy's run labelled moving when the median world point of its mask "
                  "(eroded, valid depth, ground-truth pose) moves faster than `speed_threshold_mps` over "
                  "±`window_frames` frames (0.5 m/s and 3; both in each run's metrics.json, `motion_labels`); "
                  "furniture classes always still. Moving people: share of "
                  "moving (frame, person) pairs excluded, from each id's third frame in view; standing people: "
                  "share of still pairs used; furniture: share of pairs excluded; ids per person: distinct person "
                  "ids over the most people in one frame (1.00 = no id churn). ATE RMSE in cm.", ""]
        lines += rtable
        if rnotes:
            lines += ["", *(f"- {n}" for n in rnotes)]
    lines += ["", "## Speed", "",
              "fps = processed frames / wall time of the frame loop; per stage the mean ms over the frames that "
              "ran it (their count in brackets; mapping runs on keyframes only).", ""]
    lines += _speed_table(seqs)
    lines += ["", "## Plots", ""]
    for s in seqs:
        p = s.get("plots") or {}
        if p.get("trajectory"):
            lines.append(f"![{s['sequence']} trajectory]({p['trajectory']})")
        if p.get("decisions"):
            lines.append(f"![{s['sequence']} decisions]({p['decisions']})")
        if p:
            lines.append("")
    lines += ["Trajectory plots: top view (world x-y), each estimate after the same alignment as its ATE. Decision "
              "timelines: per object, grey = used as static, red = excluded, tick = judged dynamic in that frame, "
              "blue = moving according to the ground truth; above, P(dynamic) per object against theta.", ""]
    return "\n".join(lines)
