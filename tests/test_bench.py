"""`gassidy bench`: report.md / report.json structure, numbers equal to the runs' own
metrics.json and to an ATE recomputed by evo from the written files, the ground truth
behind the plots against the rendered labels, suite selection with absent TUM / BONN
folders, a failing run, the results page the bench run writes (its parts, from fake
reports, in tests/test_results_page.py), and the paper's numbers against the paper's LaTeX."""
from __future__ import annotations

import json
import re

import pytest
from evo_reference import evo_ate_cm
from fast_settings import FAST, FAST_ARGS, W

from app.bench.reference import ATE, MAP_QUALITY, reference_for
from app.bench.runs import RunSpec
from app.bench.suites import SUITES, select
from app.bench.truth import run_truth
from app.cli import main
from gassidy_core.slam.outputs import read_decisions

FRAMES = 5
from shared_material import PAPER
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """One tiny bench: synthetic/walking, Gassidy + baseline, 5 frames at 64x48, writing its
    results page to OUT/../docs/results.md."""
    out = tmp_path_factory.mktemp("bench") / "report"
    rc = main(["bench", "--sequence", "synthetic/walking", "--frames", str(FRAMES), *FAST_ARGS, "--out", str(out),
               "--results-page", str(out.parent / "docs" / "results.md")])
    report = json.loads((out / "report.json").read_text())
    return rc, out, report


def test_report_holds_tables_machine_commit_config_and_plots(bench):
    rc, out, r = bench
    assert rc == 0
    assert r["schema"] == "gassidy-bench/1"
    assert r["command"].startswith("gassidy bench --suite synthetic --sequence synthetic/walking --frames 5")
    for key in ("cpu", "usable_cores", "torch", "render_backend"):
        assert r["machine"][key], key
    assert r["machine"]["render_backend"] in ("cpu", "reference", "gsplat")
    assert r["git"]["commit"] is None or re.fullmatch(r"[0-9a-f]{40}", r["git"]["commit"])
    assert isinstance(r["git"]["dirty"], (bool, type(None)))
    assert r["settings"]["overrides"][-len(FAST):] == FAST   # the user's --set come after the suite's
    [seq] = r["sequences"]
    assert seq["sequence"] == "synthetic/walking" and seq["reference"] == {"ate": {}, "map": {}, "others_ate_cm": {}}
    assert set(seq["runs"]) == {"gassidy", "baseline"}
    for mode, run in seq["runs"].items():
        assert run["ok"] and run["error"] is None and run["frames"] == FRAMES
        assert run["config"]["slam"]["dynamic"] is (mode == "gassidy")
        assert run["config"]["data"]["width"] == W
        assert ("--baseline" in run["command"]) is (mode == "baseline")
        assert (out / run["out_dir"] / "trajectory.txt").is_file()
    md = (out / "report.md").read_text()
    for heading in ("## Tracking", "## Map quality", "## Dynamic-object decisions", "## Speed", "## Plots"):
        assert heading in md
    assert r["command"] in md and (r["git"]["commit"] or "unknown") in md and r["machine"]["cpu"] in md
    for run in seq["runs"].values():
        assert run["command"] in md
    # the plots exist, are PNGs and are linked from the report
    assert set(seq["plots"]) == {"trajectory", "decisions"}
    for rel in seq["plots"].values():
        assert (out / rel).read_bytes()[:8] == PNG_MAGIC
        assert f"]({rel})" in md


def test_bench_writes_its_section_of_the_results_page(bench):
    """The tiny bench above, run with --results-page: its section holds the commit and the
    clean / dirty marker, the machine, the kernel calibration, the date, the command and the
    sequence's table with the numbers of report.json; the plots are copied beside the page."""
    from app.bench.report import fmt_number
    from app.bench.results_page import PREAMBLE, section_id, sections

    rc, out, r = bench
    assert rc == 0
    page = out.parent / "docs" / "results.md"
    text = page.read_text()
    assert text.startswith(PREAMBLE)
    assert section_id(r) == "synthetic-full" and list(sections(text)) == ["synthetic-full"]
    body = sections(text)["synthetic-full"]
    g = r["git"]
    if g["commit"]:
        assert f"- commit: `{g['commit']}` ({'dirty tree' if g['dirty'] else 'clean tree'}" in body
    assert r["machine"]["cpu"] in body and r["created"] in body
    assert f"```\n{r['command']}\n```" in body and "--results-page" in r["command"]
    cal = r["calibration_ms"]
    assert isinstance(cal, list) and len(cal) == 2
    if cal[0] is not None:
        assert 0 < cal[0] < 10_000 and f"{cal[0]:.1f} ms before the runs" in body
    assert r["settings"]["departures"][:2] == ["--sequence synthetic/walking", f"--frames {FRAMES}"]
    assert "**not the suite's own run**: `--sequence synthetic/walking`" in body
    runs = r["sequences"][0]["runs"]
    assert "### `synthetic/walking`" in body
    for label, key in (("ATE RMSE (cm)", "ate_rmse_cm"), ("ATE Std (cm)", "ate_std_cm")):
        cells = [fmt_number(runs[m]["trajectory"][key]) for m in ("gassidy", "baseline")]
        assert f"| {label} | {cells[0]} | {cells[1]} |" in body
    assert f"| fps | {runs['gassidy']['speed']['fps']:.3f} | {runs['baseline']['speed']['fps']:.3f} |" in body
    dec = runs["gassidy"]["decisions"]
    assert f"| exclusions: TP / FP / FN | {dec['true_positives']} / {dec['false_positives']} / " \
           f"{dec['false_negatives']} |" in body
    for kind in ("trajectory", "decisions"):
        link = f"results/synthetic-full/synthetic_walking_{kind}.png"
        assert f"[{kind}]({link})" in body
        assert (page.parent / link).read_bytes()[:8] == PNG_MAGIC
    assert str(out / "report.md") in body


def test_report_numbers_equal_each_runs_metrics_json(bench):
    _, out, r = bench
    [seq] = r["sequences"]
    md = (out / "report.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| `synthetic/walking` | 5 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    for mode, (rmse_col, std_col) in (("gassidy", (2, 3)), ("baseline", (4, 5))):
        run = seq["runs"][mode]
        m = json.loads((out / run["out_dir"] / "metrics.json").read_text())["metrics"]
        assert run["trajectory"] == m["trajectory"]
        assert run["speed"] == m["speed"]
        assert run["images"] == {k: v for k, v in m["images"].items() if k != "per_frame"}
        if m["decisions"] is None:
            assert run["decisions"] is None
        else:
            assert run["decisions"] == {k: v for k, v in m["decisions"].items() if k != "per_frame"}
        if isinstance(m["motion_labels"], dict):
            assert run["motion_labels"] == {k: v for k, v in m["motion_labels"].items() if k != "per_frame"}
        else:
            assert run["motion_labels"] == m["motion_labels"]
        assert cells[rmse_col] == f"{m['trajectory']['ate_rmse_cm']:.2f}"
        assert cells[std_col] == f"{m['trajectory']['ate_std_cm']:.2f}"
        assert f"| {m['speed']['fps']:.3f} |" in md


def test_report_ate_equals_evo_on_the_written_files(bench):
    _, out, r = bench
    [seq] = r["sequences"]
    gt_file = out / "runs" / "synthetic_walking" / "groundtruth.txt"
    for run in seq["runs"].values():
        rmse, std, pairs = evo_ate_cm(gt_file, out / run["out_dir"] / "trajectory.txt")
        assert pairs == run["trajectory"]["pairs"] == FRAMES
        assert rmse == pytest.approx(run["trajectory"]["ate_rmse_cm"], abs=1e-4)
        assert std == pytest.approx(run["trajectory"]["ate_std_cm"], abs=1e-4)


def test_timeline_ground_truth_equals_the_rendered_labels(bench):
    """The moving ids the timeline draws (from the analytic motion, no rendering) against
    the labels the synthetic frames carry (rendered), restricted to ids in view."""
    from gassidy_core.config import load_config
    from gassidy_core.slam.pipeline import dataset_from_config

    _, out, r = bench
    run_dir = out / r["sequences"][0]["runs"]["gassidy"]["out_dir"]
    decisions = read_decisions(run_dir / "decisions.jsonl").records
    truth = run_truth(RunSpec("synthetic/walking", str(run_dir)), decisions)
    ds = dataset_from_config("synthetic/walking", load_config(run_dir / "config.yaml"))
    assert len(ds) == FRAMES and set(truth.moving) == set(range(FRAMES))
    for i in range(FRAMES):
        lab = ds.label(i)
        assert truth.moving[i] == set(lab["moving"]) & set(lab["present"])
    # and they agree with the run's own decision counts: every moving id in view is a TP or FN
    dec = r["sequences"][0]["runs"]["gassidy"]["decisions"]
    assert dec["true_positives"] + dec["false_negatives"] == sum(len(v) for v in truth.moving.values())


def test_absent_real_sequences_are_skipped_with_a_line_each(tmp_path, capsys, monkeypatch):
    root = tmp_path / "data"
    (root / "tum" / "rgbd_dataset_freiburg3_walking_xyz").mkdir(parents=True)  # present, sorted by dataset
    sel = select("all", str(root))
    assert sel.present[:len(SUITES["synthetic"])] == list(SUITES["synthetic"]) and "tum/walk_xyz" in sel.present
    skipped = dict(sel.skipped)
    assert set(skipped) == set(SUITES["tum"] + SUITES["bonn"]) - {"tum/walk_xyz"}
    assert "rgbd_bonn_balloon2" in skipped["bonn/balloon2"] and str(root) in skipped["bonn/balloon2"]
    assert "bonn" in skipped["bonn/balloon2"].split("download:")[1]

    out = tmp_path / "b"
    monkeypatch.chdir(tmp_path)      # where the default results page would go
    assert main(["bench", "--suite", "bonn", "--data-root", str(root), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    for name in SUITES["bonn"]:
        assert f"skipping {name}: folder rgbd_bonn_" in err
    r = json.loads((out / "report.json").read_text())
    assert r["sequences"] == [] and [s["sequence"] for s in r["skipped"]] == list(SUITES["bonn"])
    assert r["calibration_ms"] is None       # nothing ran, nothing timed
    assert "## Skipped" in (out / "report.md").read_text()
    # the suite as defined, but nothing ran: the default page keeps the suite's last results
    assert "results page docs/results.md left as it is: no sequence ran" in err
    assert not (tmp_path / "docs").exists()


def test_a_failing_run_is_reported_with_its_message_and_exit_1(tmp_path):
    """A TUM folder that exists but holds nothing: both runs fail, the report says why."""
    root = tmp_path / "data"
    (root / "rgbd_dataset_freiburg3_walking_xyz").mkdir(parents=True)
    out = tmp_path / "b"
    rc = main(["bench", "--sequence", "tum/walk_xyz", "--data-root", str(root), "--frames", "3", *FAST_ARGS,
               "--no-plots", "--no-results-page", "--runs-dir", str(tmp_path / "elsewhere"), "--out", str(out)])
    assert rc == 1
    r = json.loads((out / "report.json").read_text())
    [seq] = r["sequences"]
    assert seq["reference"]["ate"]["gassidy"]["ate_rmse_cm"] == 3.5
    for mode, run in seq["runs"].items():
        assert (out / run["out_dir"]).resolve() == (tmp_path / "elsewhere" / "tum_walk_xyz" / mode).resolve()
        assert not run["ok"] and run["returncode"] == 2
        assert "rgb.txt" in run["error"] or "associations.txt" in run["error"]
    md = (out / "report.md").read_text()
    assert "## Failed runs" in md and "| `tum/walk_xyz` |" in md and "| 3.5 / 1.6 |" in md


def test_bad_override_is_refused_before_any_run(tmp_path, capsys):
    assert main(["bench", "--set", "dynamics.theta=2", "--out", str(tmp_path / "b")]) == 2
    assert "dynamics.theta" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


@pytest.mark.skipif(not PAPER.is_file(), reason=f"the paper's LaTeX is not at {PAPER} (../shared is absent)")
def test_published_numbers_match_the_papers_tables():
    """The Gassidy and GS-SLAM rows of Tables I-III, read from the LaTeX source."""
    tex = PAPER.read_text()

    def numbers(row_start: str, after: str) -> list[float]:
        chunk = tex[tex.index(after):]
        row = chunk[chunk.index(row_start):]
        row = row[:row.index("\\\\")]
        return [float(x) for x in re.findall(r"(?<![\w.])(\d+\.\d+)", row)]

    tum, bonn = SUITES["tum"], SUITES["bonn"]
    for method, start in (("gassidy", "\\textbf{GassiDy (Ours)}"), ("gs_slam", "{GS-SLAM}")):
        t1 = numbers(start, "label{table: TUM-rgbd}")
        assert [x for s in tum for x in (ATE[method][s].ate_rmse_cm, ATE[method][s].ate_std_cm)] == t1[:8]
        t2 = numbers(start, "label{table: BONN Dynamic RGB-D}")
        assert [x for s in bonn for x in (ATE[method][s].ate_rmse_cm, ATE[method][s].ate_std_cm)] == t2[:10]
    t3 = tex[tex.index("label{table:bonn-results-vertical}"):]
    for metric, scale in (("psnr_db", 1.0), ("ssim", 100.0), ("lpips", 100.0)):
        block = t3[t3.index("textbf{" + {"psnr_db": "PSNR", "ssim": "SSIM", "lpips": "LPIPS"}[metric] + "}"):]
        for s, name in zip(bonn, ("balloon}", "balloon2}", "ps\\_track}", "ps\\_track2}", "mv\\_box2}")):
            row = block[block.index("\\textit{" + name):]
            row = row[:row.index("\\\\")]
            vals = [float(x) for x in re.findall(r"(?<![\w.])(\d+\.\d+)", row)]
            assert round(getattr(MAP_QUALITY["gs_slam"][s], metric) * scale, 1) == vals[0]
            assert round(getattr(MAP_QUALITY["gassidy"][s], metric) * scale, 1) == vals[-1]
    assert reference_for("bonn/person_tracking") == reference_for("bonn/ps_track")


def test_real_suite_names_the_shared_slices_with_published_references(tmp_path):
    """`--suite real` is the three real slices, crowd_420 by its short name; their rows
    carry other systems' published whole-sequence ATE as reference columns (and `all` does
    not pull them in). crowd_420 is no download."""
    from app.bench.suites import _candidates
    from gassidy_core.data.registry import SEQUENCES, resolve, sequence_folder

    assert SUITES["real"] == ("bonn/crowd", "bonn/crowd_420", "tum/fr1_rpy")
    assert "bonn/crowd" not in _candidates("all") and "bonn/crowd_420" not in _candidates("all")
    ref = reference_for("bonn/crowd")
    assert ref["others_ate_cm"]["DynaSLAM"] == 1.6 and ref["ate"] == {}
    assert reference_for("bonn/crowd_420")["others_ate_cm"] == ref["others_ate_cm"]
    assert reference_for("tum/fr1_rpy")["others_ate_cm"]["ORB-SLAM3"] == 2.2
    # the short name opens the sliced folder, flat or under bonn/; it is not a download
    (tmp_path / "bonn" / "rgbd_bonn_crowd_420").mkdir(parents=True)
    assert resolve("bonn/crowd_420", tmp_path) == tmp_path / "bonn" / "rgbd_bonn_crowd_420"
    assert sequence_folder("bonn/crowd_420") is None and "bonn/crowd_420" not in SEQUENCES
    sel = select("real", str(tmp_path / "none"))
    assert "not downloadable" in dict(sel.skipped)["bonn/crowd_420"]


def _real_run(ate: float, motion) -> dict:
    return {"command": "gassidy run ...", "out_dir": "runs/x", "ok": True, "error": None, "returncode": 0,
            "wall_s": 1.0, "frames": 30, "trajectory": {"ate_rmse_cm": ate, "ate_std_cm": 1.0}, "images": None,
            "decisions": None, "decisions_note": "no labels", "motion_labels": motion, "speed": None,
            "flags": {}, "config": None}


def test_real_table_copies_the_label_scored_figures_of_each_run():
    """One row per real slice: ATE of both modes and Gassidy's motion_labels figures as the
    runs' metrics.json hold them; a run without labels gets dashes and its reason."""
    from app.bench.report import build_report, render_markdown

    motion = {"moving_people": {"pairs": 69, "share_excluded": 0.9130434782608695},
              "standing_people": {"pairs": 12, "share_used": 0.25},
              "furniture": {"pairs": 38, "share_excluded": 0.10526315789473684},
              "ids_per_person": 1.5, "ids": {"person": {"ids": 6, "max_in_one_frame": 4, "ids_per_object": 1.5}},
              "counts": {"pairs": 122, "labelled": 117}}
    seqs = [{"sequence": "bonn/crowd_420", "kind": "bonn", "reference": {}, "plots": {},
             "runs": {"gassidy": _real_run(8.05, motion), "baseline": _real_run(9.5, "no decisions to score")}},
            {"sequence": "tum/fr1_rpy", "kind": "tum", "reference": {}, "plots": {},
             "runs": {"gassidy": _real_run(1.25, "no labels: the run had no object masks"),
                      "baseline": _real_run(1.5, "x")}},
            {"sequence": "synthetic/walking", "kind": "synthetic", "reference": {}, "plots": {},
             "runs": {"gassidy": _real_run(0.5, motion)}}]
    report = build_report(command="gassidy bench --suite real", suite="real", settings={"name": "real"},
                          machine={}, git={}, skipped=[], sequences=seqs, created="now", total_wall_s=1.0)
    md = render_markdown(report)
    assert "## Real sequences: decisions against motion from the ground truth" in md
    row = next(line for line in md.splitlines() if line.startswith("| `bonn/crowd_420` | 30 | 8.05 | 9.50 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[4:] == ["91.3 (69)", "25.0 (12)", "10.5 (38)", "1.50 (6 / 4)", "117 / 122"]
    row = next(line for line in md.splitlines() if line.startswith("| `tum/fr1_rpy` | 30 | 1.25 | 1.50 |"))
    assert "— (—)" in row and "`tum/fr1_rpy`: no labels: the run had no object masks." in md
    real = md[md.index("## Real sequences"):md.index("## Speed")]
    assert "synthetic/walking" not in real


def test_kernel_speed_calibration_times_the_kernel_and_says_none_without_it(monkeypatch):
    from app.bench import machine
    from gassidy_core.render import cpu as cpu_ext

    if not cpu_ext.available():
        pytest.skip("the C++ CPU rasterizer could not be built here (no compiler?)")
    one = machine.kernel_speed_ms(n=2000, iters=5)
    big = machine.kernel_speed_ms(n=20000, iters=5)
    assert one is not None and 0 < one < big      # it measures work: 10x the Gaussians cost more

    def broken():
        raise RuntimeError("no compiler")

    monkeypatch.setattr("gassidy_core.render.cpu_backend.load_extension", broken)
    assert machine.kernel_speed_ms(iters=1) is None
