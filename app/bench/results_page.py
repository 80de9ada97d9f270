"""The results page (``docs/results.md`` by default) that `gassidy bench` rewrites.

Several suites share one page: each bench run owns one section, delimited by HTML
comments that Markdown does not show,

    <!-- suite:real -->
    ...
    <!-- /suite:real -->

and a run replaces only its own section, keeping every other byte of the page (the
other suites' sections, and any text around them) as it was. A page that does not exist
yet starts with :data:`PREAMBLE`. The section id is the suite with its settings
(``real``, ``synthetic-quick``, ``synthetic-full``, ``tum-full``, ...), so the quick and
the full run of a suite keep a section each.

A section holds what ran: the git commit and whether the checkout was clean or dirty,
the machine, the kernel calibration before and after the runs, the date, the exact
command line and, when the run departs from the suite's own (``--sequence``,
``--frames``, ``--config``, ``--set``), by which arguments; then per sequence one table,
Gassidy beside the static baseline: ATE RMSE / Std, fps, the decision scores and the
scores against the motion labels of real sequences, as report.json holds them (copied,
never recomputed), and links to the plots. The plots are copied beside the page
(``docs/results/<section id>/*.png`` for ``docs/results.md``), re-encoded with a 64-colour
palette to keep the committed files small; a section's folder is emptied of PNGs before
its run's plots go in, so no stale plot outlives its section.
"""
from __future__ import annotations

import os
import re
import shutil
from pathlib import Path
from typing import Any, Mapping, Sequence

from app.bench.report import (
    MODES,
    calibration_text,
    fmt_number,
    git_text,
    machine_text,
    software_text,
)
from gassidy_core.errors import GassidyError

__all__ = ["DEFAULT_PAGE", "PREAMBLE", "section_id", "render_section", "merge_section", "sections",
           "write_results_page", "departures"]

DEFAULT_PAGE = "docs/results.md"
PREAMBLE = """# Results

Written by `gassidy bench` (`app/bench/results_page.py`), not by hand: each suite's run
replaces its own section (between two HTML comments naming it, `suite:<id>` and
`/suite:<id>`) and leaves the others as they are. Every number is copied from the runs' `metrics.json` through the bench's
`report.json`; each section names the commit, the machine and the command that made it.
ATE in cm after SE(3) Umeyama alignment; fps = processed frames / wall time of the frame
loop, comparable only between sections of similar kernel calibration.
"""
_MODE_TITLES = {"gassidy": "Gassidy", "baseline": "static baseline"}
_SECTION = re.compile(r"<!-- suite:(?P<id>[\w.-]+) -->\n?(?P<body>.*?)<!-- /suite:(?P=id) -->\n?", re.DOTALL)
_MARKER = re.compile(r"<!-- (/?)suite:([\w.-]+) -->")
_PALETTE_COLOURS = 64


def section_id(report: Mapping[str, Any]) -> str:
    """``real`` for the real suite, else ``<suite>-<settings name>`` (synthetic-quick)."""
    suite = str(report.get("suite") or "bench")
    name = str((report.get("settings") or {}).get("name") or "")
    sid = suite if name in ("", suite) else f"{suite}-{name}"
    return re.sub(r"[^\w.-]", "_", sid)


def sections(text: str) -> dict[str, str]:
    """{section id: its text between the markers} of a page, in page order. Raises
    GassidyError on a marker without its partner (the page was edited by hand): rewriting
    such a page could drop what lies between."""
    found = {m.group("id"): m.group("body") for m in _SECTION.finditer(text)}
    opened = [m.group(2) for m in _MARKER.finditer(text) if not m.group(1)]
    closed = [m.group(2) for m in _MARKER.finditer(text) if m.group(1)]
    for sid in sorted(set(opened) | set(closed)):
        if opened.count(sid) != 1 or closed.count(sid) != 1 or sid not in found:
            raise GassidyError(f"the results page has {opened.count(sid)} opening and {closed.count(sid)} closing "
                               f"marker(s) of section {sid!r} (expected one pair, opening first); fix the page "
                               "by hand or write another with --results-page")
    return found


def merge_section(text: str | None, sid: str, body: str) -> str:
    """The page ``text`` (None: a new page) with section ``sid`` set to ``body``: replaced
    where it is, else appended at the end; everything else kept byte for byte."""
    block = f"<!-- suite:{sid} -->\n{body.rstrip()}\n<!-- /suite:{sid} -->\n"
    if text is None:
        return PREAMBLE + "\n" + block
    if sid in sections(text):
        m = next(m for m in _SECTION.finditer(text) if m.group("id") == sid)
        return text[:m.start()] + block + text[m.end():]
    return text.rstrip("\n") + "\n\n" + block


# ----------------------------------------------------------------------------- one section


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, Mapping):
            return None
        d = d.get(k)
    return d


def _percent_pairs(block: Any, share: str) -> str:
    if not isinstance(block, Mapping):
        return "—"
    v = block.get(share)
    return f"{fmt_number(None if v is None else 100 * v, 1)} ({block.get('pairs', '—')})"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _sequence_table(seq: Mapping[str, Any]) -> tuple[list[str], list[str]]:
    """One sequence's table (a row per figure, a column per mode) and the notes under it."""
    runs = {m: seq.get("runs", {}).get(m) for m in MODES}
    present = [m for m in MODES if runs[m] is not None]
    rows: list[list[str]] = []

    def row(label: str, value) -> None:
        rows.append([label, *(_cell(value(runs[m])) for m in present)])

    row("frames", lambda r: str(_get(r, "frames") or "—"))
    row("ATE RMSE (cm)", lambda r: fmt_number(_get(r, "trajectory", "ate_rmse_cm")))
    row("ATE Std (cm)", lambda r: fmt_number(_get(r, "trajectory", "ate_std_cm")))
    row("fps", lambda r: fmt_number(_get(r, "speed", "fps"), 3))
    if any(isinstance(_get(runs[m], "images"), Mapping) for m in present):
        row("PSNR dB, static pixels with depth: with the frame's exposure / the map's own colour", lambda r: (
            f"{fmt_number(_get(r, 'images', 'psnr_static_depth_db'), 1)} / "
            f"{fmt_number(_get(r, 'images', 'psnr_static_depth_without_exposure_db'), 1)}"
            if isinstance(_get(r, "images"), Mapping) else "—"))
        row("… of that: keyframes (scored after the map was fitted to them) / the other frames", lambda r: (
            f"{fmt_number(_get(r, 'images', 'psnr_static_depth_db_keyframes'), 1)} / "
            f"{fmt_number(_get(r, 'images', 'psnr_static_depth_db_other_frames'), 1)}"
            if isinstance(_get(r, "images"), Mapping) else "—"))
    notes = []
    if any(isinstance(_get(runs[m], "decisions"), Mapping) for m in present):
        row("exclusions: precision / recall", lambda r: (
            f"{fmt_number(_get(r, 'decisions', 'precision'))} / {fmt_number(_get(r, 'decisions', 'recall'))}"
            if isinstance(_get(r, "decisions"), Mapping) else "—"))
        row("exclusions: TP / FP / FN", lambda r: (
            " / ".join(str(_get(r, "decisions", k)) for k in ("true_positives", "false_positives", "false_negatives"))
            if isinstance(_get(r, "decisions"), Mapping) else "—"))
    elif _get(runs.get("gassidy"), "decisions_note"):
        notes.append(f"decisions: {_get(runs['gassidy'], 'decisions_note')}")
    if any(isinstance(_get(runs[m], "motion_labels"), Mapping) for m in present):
        def ml(r):
            v = _get(r, "motion_labels")
            return v if isinstance(v, Mapping) else {}

        row("moving people excluded % (pairs)", lambda r: _percent_pairs(ml(r).get("moving_people"), "share_excluded"))
        row("standing people used % (pairs)", lambda r: _percent_pairs(ml(r).get("standing_people"), "share_used"))
        row("furniture excluded % (pairs)", lambda r: _percent_pairs(ml(r).get("furniture"), "share_excluded"))
        row("ids per person (ids / most in a frame)", lambda r: (
            f"{fmt_number(ml(r).get('ids_per_person'))} ({_get(ml(r), 'ids', 'person', 'ids') or '—'} / "
            f"{_get(ml(r), 'ids', 'person', 'max_in_one_frame') or '—'})" if ml(r) else "—"))
        row("labelled / all (frame, object) pairs", lambda r: (
            f"{_get(ml(r), 'counts', 'labelled')} / {_get(ml(r), 'counts', 'pairs')}" if ml(r) else "—"))
    elif isinstance(_get(runs.get("gassidy"), "motion_labels"), str):
        notes.append(f"motion labels: {runs['gassidy']['motion_labels']}")
    for m in present:
        if not _get(runs[m], "ok"):
            notes.append(f"the {_MODE_TITLES[m]} run failed (exit {_get(runs[m], 'returncode')}): "
                         f"{_get(runs[m], 'error')}")
    header = ["", *(_MODE_TITLES[m] for m in present)]
    table = ["| " + " | ".join(header) + " |", "| --- |" + " ---: |" * len(present),
             *("| " + " | ".join(r) + " |" for r in rows)]
    return table, notes


def _published(seq: Mapping[str, Any]) -> str | None:
    ref = seq.get("reference") or {}
    parts = [f"paper's {name} {r['ate_rmse_cm']:.1f}" for key, name in (("gassidy", "Gassidy"), ("gs_slam", "GS-SLAM"))
             if (r := _get(ref, "ate", key))]
    parts += [f"{name} {v:.1f}" for name, v in (ref.get("others_ate_cm") or {}).items()]
    return ("published ATE RMSE (cm), whole sequences at 640x480, for reference only: " + ", ".join(parts)
            if parts else None)


def render_section(report: Mapping[str, Any], plots: Mapping[str, Mapping[str, str]] | None = None,
                   report_path: str | None = None) -> str:
    """The Markdown of one bench run's section (without its markers). ``plots``:
    {sequence: {"trajectory" | "decisions": link relative to the page}}; ``report_path``:
    where the run's full report.md is (as text: it may be outside the repository)."""
    st = report.get("settings") or {}
    m = report.get("machine") or {}
    sid = section_id(report)
    lines = [f"## Suite `{report.get('suite')}`" + (f" ({st['name']})" if st.get("name") and sid != st["name"] else ""),
             "", f"- commit: {git_text(report.get('git') or {})}",
             f"- machine: {machine_text(m)}; {software_text(m)}; threads per run: "
             f"{st.get('threads_per_run') or 'torch default'}, runs in parallel: {st.get('jobs', 1)}",
             f"- kernel calibration: {calibration_text(report.get('calibration_ms'))}",
             f"- date: {report.get('created')}; total wall time {fmt_number(report.get('total_wall_s'), 0)} s"]
    departures = st.get("departures") or []
    lines.append("- the suite as defined (its sequences, frames and config)" if not departures else
                 "- **not the suite's own run**: " + ", ".join(f"`{d}`" for d in departures))
    if report_path:
        lines.append(f"- full report (map quality, time per stage, each run's command): `{report_path}`")
    lines += ["", "```", str(report.get("command")), "```"]
    skipped = report.get("skipped") or []
    if skipped:
        lines += ["", "Skipped: " + "; ".join(f"`{k['sequence']}` ({k['reason']})" for k in skipped)]
    seqs = report.get("sequences") or []
    if not seqs:
        lines += ["", "No sequence ran."]
    for seq in seqs:
        table, notes = _sequence_table(seq)
        lines += ["", f"### `{seq['sequence']}`", "", *table]
        pub = _published(seq)
        extra = [*notes, *([pub] if pub else [])]
        if extra:
            lines += ["", *(f"- {_cell(n)}" for n in extra)]
        links = (plots or {}).get(seq["sequence"]) or {}
        if links:
            lines += ["", "Plots: " + " · ".join(f"[{kind}]({link})" for kind, link in links.items())]
        elif seq.get("plot_note"):
            lines += ["", f"Plots: none ({seq['plot_note']})."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- the page file


def _copy_small(src: Path, dest: Path) -> None:
    """``src`` as a palette PNG (64 colours, no dithering: the plots are flat colours and
    lines); a plain copy where Pillow cannot do it."""
    try:
        from PIL import Image

        with Image.open(src) as im:
            im.convert("RGB").quantize(_PALETTE_COLOURS, method=Image.Quantize.MEDIANCUT,
                                       dither=Image.Dither.NONE).save(dest, "PNG", optimize=True)
    except Exception:  # noqa: BLE001 - no Pillow, an odd file: the original is still a picture
        shutil.copyfile(src, dest)


def _copy_plots(report: Mapping[str, Any], report_dir: Path, page: Path, sid: str) -> dict[str, dict[str, str]]:
    """The run's plots copied to ``<page folder>/<page stem>/<sid>/``; {sequence: {kind:
    link relative to the page}}. The folder's old PNGs go first."""
    folder = page.parent / page.stem / sid
    if folder.is_dir():
        for old in folder.glob("*.png"):
            old.unlink()
    links: dict[str, dict[str, str]] = {}
    for seq in report.get("sequences") or []:
        for kind, rel in (seq.get("plots") or {}).items():
            src = report_dir / rel
            if not src.is_file():
                continue
            folder.mkdir(parents=True, exist_ok=True)
            dest = folder / src.name
            _copy_small(src, dest)
            links.setdefault(seq["sequence"], {})[kind] = os.path.relpath(dest, page.parent).replace(os.sep, "/")
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    return links


def write_results_page(report: Mapping[str, Any], report_dir: str | Path, page: str | Path) -> Path:
    """Replace this run's section of ``page`` (creating the page if need be), copying the
    plots the report links (relative to ``report_dir``) beside it. The page is replaced
    atomically; an unreadable one (unpaired markers) raises GassidyError before anything
    is written."""
    page = Path(page).expanduser()
    report_dir = Path(report_dir)
    sid = section_id(report)
    old = page.read_text() if page.is_file() else None
    if old is not None:
        sections(old)  # refuse a damaged page before touching its plots
    page.parent.mkdir(parents=True, exist_ok=True)
    links = _copy_plots(report, report_dir, page, sid)
    md = report_dir / "report.md"
    body = render_section(report, links, str(md) if md.is_file() else None)
    tmp = page.with_name(page.name + ".tmp")
    tmp.write_text(merge_section(old, sid, body))
    tmp.replace(page)
    return page


def departures(*, sequences: Sequence[str], frames: int | None, config: str | None,
               overrides: Sequence[str]) -> list[str]:
    """The arguments by which a bench departs from its suite's own run (what changes the
    numbers: which sequences, how many frames, which config); [] for the suite as defined."""
    out = [f"--sequence {s}" for s in sequences]
    if frames is not None:
        out.append(f"--frames {frames}")
    if config:
        out.append(f"--config {config}")
    out += [f"--set {kv}" for kv in overrides]
    return out
