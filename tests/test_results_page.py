"""The results page `gassidy bench` rewrites (app/bench/results_page.py), from report.json-
like inputs: one section per suite, a run replacing only its own; the commit and the
clean / dirty marker; the plots copied beside the page; a damaged page refused; when the
default page is written; and git_info not counting the bench's own outputs as changes.
The end-to-end check (a real tiny bench writing its page) is in tests/test_bench.py,
on that file's bench run."""
from __future__ import annotations

import argparse
import shutil
import subprocess

import pytest

from app.bench.machine import git_info
from app.bench.results_page import (
    PREAMBLE,
    departures,
    merge_section,
    render_section,
    section_id,
    sections,
    write_results_page,
)
from gassidy_core.errors import GassidyError

SHA = "0123456789abcdef0123456789abcdef01234567"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(ate: float, fps: float, *, decisions=None, motion=None, ok=True, images=None) -> dict:
    return {"command": "gassidy run ...", "out_dir": "runs/x", "ok": ok, "error": None if ok else "boom",
            "returncode": 0 if ok else 1, "wall_s": 1.0, "frames": 30,
            "trajectory": {"ate_rmse_cm": ate, "ate_std_cm": ate / 2}, "images": images, "decisions": decisions,
            "decisions_note": None if decisions else "no labels", "motion_labels": motion,
            "speed": {"fps": fps}, "flags": {}, "config": None}


MOTION = {"moving_people": {"pairs": 69, "share_excluded": 0.9130434782608695},
          "standing_people": {"pairs": 12, "share_used": 0.25},
          "furniture": {"pairs": 38, "share_excluded": 0.10526315789473684},
          "ids_per_person": 1.5, "ids": {"person": {"ids": 6, "max_in_one_frame": 4}},
          "counts": {"pairs": 122, "labelled": 117}}
IMAGES = {"psnr_static_depth_db": 23.75, "psnr_static_depth_without_exposure_db": 19.04,
          "psnr_static_depth_db_keyframes": 27.96, "psnr_static_depth_db_other_frames": 21.04}
DECISIONS = {"frames": 30, "true_positives": 18, "false_positives": 6, "false_negatives": 3, "precision": 0.75,
             "recall": 0.8571428571428571, "objects": {}}


def _report(suite: str, name: str, *, ate: float = 8.05, dirty: bool | None = False, plots=None,
            departed=(), command: str | None = None) -> dict:
    seq = "bonn/crowd" if suite == "real" else "synthetic/walking"
    return {
        "schema": "gassidy-bench/1", "created": "2026-01-02T03:04:05+00:00", "suite": suite,
        "command": command or f"gassidy bench --suite {suite}" + (" --quick" if name == "quick" else ""),
        "settings": {"name": name, "jobs": 1, "threads_per_run": None, "departures": list(departed)},
        "machine": {"cpu": "Test CPU 9000", "cpu_flags": ["avx2"], "usable_cores": 2, "logical_cores": 2,
                    "memory_gb": 8.0, "os": "Linux", "torch": "2.x", "torch_threads": 2, "python": "3.11",
                    "render_backend": "cpu"},
        "git": {"commit": SHA, "dirty": dirty, "changed": ["gassidy_core/slam/system.py"] if dirty else []},
        "calibration_ms": [70.25, 74.5], "skipped": [],
        "sequences": [{"sequence": seq, "kind": seq.split("/")[0], "plots": plots or {},
                       "reference": {"ate": {}, "map": {}, "others_ate_cm": {"DynaSLAM": 1.6}} if suite == "real"
                       else {},
                       "runs": {"gassidy": _run(ate, 0.51, decisions=DECISIONS, motion=MOTION if suite == "real"
                                                else None, images=IMAGES),
                                "baseline": _run(ate + 1, 0.84, motion="no decisions to score")}}],
        "total_wall_s": 123.4,
    }


def test_section_ids_keep_suites_and_their_settings_apart():
    assert section_id(_report("real", "real")) == "real"
    assert section_id(_report("synthetic", "quick")) == "synthetic-quick"
    assert section_id(_report("synthetic", "full")) == "synthetic-full"


def test_a_suites_run_replaces_its_own_section_and_keeps_the_others(tmp_path):
    page = tmp_path / "docs" / "results.md"
    write_results_page(_report("real", "real", ate=8.05), tmp_path, page)
    write_results_page(_report("synthetic", "quick", ate=1.65), tmp_path, page)
    first = page.read_text()
    assert first.startswith(PREAMBLE) and first.count("# Results") == 1
    assert list(sections(first)) == ["real", "synthetic-quick"]
    synthetic_before = sections(first)["synthetic-quick"]

    # text a person added between the sections survives too
    page.write_text(first.replace("<!-- suite:synthetic-quick -->", "A note kept.\n\n<!-- suite:synthetic-quick -->"))
    write_results_page(_report("real", "real", ate=3.25), tmp_path, page)
    text = page.read_text()
    got = sections(text)
    assert list(got) == ["real", "synthetic-quick"]                 # the same order, the same two
    assert got["synthetic-quick"] == synthetic_before                # untouched, byte for byte
    assert "| ATE RMSE (cm) | 3.25 | 4.25 |" in got["real"] and "8.05" not in got["real"]
    assert "| ATE RMSE (cm) | 1.65 | 2.65 |" in got["synthetic-quick"]
    assert "A note kept." in text and text.startswith(PREAMBLE)
    assert text.count("<!-- suite:real -->") == text.count("<!-- /suite:real -->") == 1


def test_section_holds_commit_machine_calibration_date_command_and_the_scores():
    body = render_section(_report("real", "real"))
    assert f"- commit: `{SHA}` (clean tree)" in body
    assert "Test CPU 9000" in body and "renderer backend: `cpu`" in body
    assert "70.2 ms before the runs, 74.5 ms after" in body
    assert "2026-01-02T03:04:05+00:00" in body
    assert "```\ngassidy bench --suite real\n```" in body
    assert "- the suite as defined" in body
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip().strip("|").split("|")[1:]]
            for line in body.splitlines() if line.startswith("| ") and "---" not in line}
    assert rows["ATE RMSE (cm)"] == ["8.05", "9.05"] and rows["ATE Std (cm)"] == ["4.03", "4.53"]
    assert rows["fps"] == ["0.510", "0.840"]
    assert rows["PSNR dB, static pixels with depth: with the frame's exposure / the map's own colour"] == \
        ["23.8 / 19.0", "—"]   # the baseline run here has no image scores
    assert rows["… of that: keyframes (scored after the map was fitted to them) / the other frames"] == \
        ["28.0 / 21.0", "—"]
    assert rows["exclusions: precision / recall"] == ["0.75 / 0.86", "—"]   # the baseline run has none
    assert rows["exclusions: TP / FP / FN"] == ["18 / 6 / 3", "—"]
    assert rows["moving people excluded % (pairs)"] == ["91.3 (69)", "—"]
    assert rows["standing people used % (pairs)"] == ["25.0 (12)", "—"]
    assert rows["furniture excluded % (pairs)"] == ["10.5 (38)", "—"]
    assert rows["ids per person (ids / most in a frame)"] == ["1.50 (6 / 4)", "—"]
    assert "DynaSLAM 1.6" in body


def test_dirty_tree_is_marked_with_the_changed_files():
    body = render_section(_report("real", "real", dirty=True))
    assert f"- commit: `{SHA}` (dirty tree: uncommitted changes to gassidy_core/slam/system.py)" in body
    assert "clean tree" not in body
    unknown = _report("real", "real")
    unknown["git"] = {"commit": None, "dirty": None, "changed": [], "note": "not a git checkout"}
    assert "- commit: unknown (not a git checkout)" in render_section(unknown)


def test_a_run_that_departs_from_its_suite_says_by_what():
    args = departures(sequences=["synthetic/static"], frames=3, config=None, overrides=["data.width=64"])
    assert args == ["--sequence synthetic/static", "--frames 3", "--set data.width=64"]
    assert departures(sequences=[], frames=None, config=None, overrides=[]) == []
    body = render_section(_report("synthetic", "quick", departed=args))
    assert ("**not the suite's own run**: `--sequence synthetic/static`, `--frames 3`, `--set data.width=64`"
            in body)


def _png(path, colour):
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGBA", (40, 30), colour).save(path)


def test_plots_are_copied_beside_the_page_and_stale_ones_removed(tmp_path):
    pytest.importorskip("PIL")
    out = tmp_path / "out"
    _png(out / "plots" / "bonn_crowd_trajectory.png", (200, 30, 30, 255))
    _png(out / "plots" / "bonn_crowd_decisions.png", (30, 30, 200, 255))
    plots = {"trajectory": "plots/bonn_crowd_trajectory.png", "decisions": "plots/bonn_crowd_decisions.png"}
    page = tmp_path / "docs" / "results.md"
    write_results_page(_report("real", "real", plots=plots), out, page)
    folder = tmp_path / "docs" / "results" / "real"
    assert sorted(p.name for p in folder.iterdir()) == ["bonn_crowd_decisions.png", "bonn_crowd_trajectory.png"]
    body = sections(page.read_text())["real"]
    for kind in plots:
        link = f"results/real/bonn_crowd_{kind}.png"
        assert f"[{kind}]({link})" in body
        assert (page.parent / link).read_bytes()[:8] == PNG_MAGIC
    # the next run of the suite without plots leaves none of the old ones behind
    write_results_page(_report("real", "real"), out, page)
    assert not folder.exists()
    assert "results/real/" not in page.read_text()


def test_a_page_with_an_unpaired_marker_is_refused_and_left_alone(tmp_path):
    page = tmp_path / "results.md"
    damaged = "# Results\n\n<!-- suite:real -->\nold numbers\n"
    page.write_text(damaged)
    with pytest.raises(GassidyError, match="section 'real'"):
        write_results_page(_report("real", "real"), tmp_path, page)
    assert page.read_text() == damaged
    assert merge_section(None, "real", "x\n").startswith(PREAMBLE)


def _args(**kw) -> argparse.Namespace:
    base = {"no_results_page": False, "results_page": None}
    return argparse.Namespace(**{**base, **kw})


def test_the_default_page_is_written_only_for_the_suite_as_defined():
    from app.commands.bench import _results_page

    seqs = [{"sequence": "synthetic/walking"}]
    page, why = _results_page(_args(), [], seqs)
    assert str(page) == "docs/results.md" and why is None
    page, why = _results_page(_args(), ["--frames 3"], seqs)
    assert page is None and "--frames 3" in why and "--results-page" in why
    page, why = _results_page(_args(), [], [])
    assert page is None and "no sequence ran" in why
    assert _results_page(_args(results_page="x/r.md"), ["--frames 3"], [])[0].as_posix() == "x/r.md"
    assert _results_page(_args(no_results_page=True), [], seqs) == (None, None)


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_git_info_does_not_count_the_bench_outputs_as_changes(tmp_path):
    repo = tmp_path / "repo"
    (repo / "docs" / "results").mkdir(parents=True)
    for rel in ("code.py", "docs/results.md", "docs/results/a.png"):
        (repo / rel).write_text("v1\n")

    def git(*args):
        subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True)

    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    outputs = [repo / "docs" / "results.md", repo / "docs" / "results"]
    clean = git_info(repo, outputs=outputs)
    assert clean["dirty"] is False and clean["changed"] == [] and len(clean["commit"]) == 40
    (repo / "docs" / "results.md").write_text("v2\n")
    (repo / "docs" / "results" / "a.png").write_text("v2\n")
    info = git_info(repo, outputs=outputs)
    assert info["dirty"] is False and info["outputs_changed"] == ["docs/results.md", "docs/results/a.png"]
    assert git_info(repo)["dirty"] is True                       # without outputs they count
    (repo / "code.py").write_text("v2\n")
    info = git_info(repo, outputs=outputs)
    assert info["dirty"] is True and info["changed"] == ["code.py"]
