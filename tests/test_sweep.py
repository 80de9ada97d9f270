"""`gassidy sweep`: grid parsing and the cartesian product (over several sequences), a
failing point recorded while the others finish, the local engine in parallel equal to
sequential, table numbers equal to each point's metrics.json, and the Ray engine on a
local Ray instance (skipped where ray is not importable)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from fast_settings import FAST_ARGS

from app.bench import runs
from app.bench.grid import check_keys, expand, parse_axis
from app.bench.runs import RunResult, RunSpec, execute, ray_unavailable_reason
from app.cli import main
from gassidy_core.errors import ConfigError

FRAMES = 4
# two points that run and one that fails config validation (theta must lie in (0, 1))
GRID = ["--grid", "theta=0.5,0.9,1.5"]


def sweep_args(out: Path, *extra: str, grid: list[str] = GRID) -> list[str]:
    return ["sweep", "--dataset", "synthetic/walking", *grid, "--frames", str(FRAMES), *FAST_ARGS, *extra,
            "--out", str(out)]


# ----------------------------------------------------------------------------- the grid


def test_axes_parse_with_aliases_and_reject_malformed_ones():
    ax = parse_axis("theta=0.99,0.999")
    assert (ax.key, ax.values, ax.given_as) == ("dynamics.theta", ("0.99", "0.999"), "theta")
    assert parse_axis("tracking.coarse_iters=20").values == ("20",)
    for bad in ("theta", "theta=", "=1,2", "theta=0.9,,0.99", "theta=0.9,0.9"):
        with pytest.raises(ConfigError, match="--grid"):
            parse_axis(bad)
    with pytest.raises(ConfigError, match="did you mean 'tracking.coarse_iters'"):
        check_keys([parse_axis("tracking.coarse_iter=3")])
    with pytest.raises(ConfigError, match="not a config key"):
        check_keys([parse_axis("tehta=0.5")])
    with pytest.raises(ConfigError, match="twice"):
        check_keys([parse_axis("theta=0.5"), parse_axis("dynamics.theta=0.6")])
    check_keys([parse_axis("theta=0.5"), parse_axis("loss.lambda_up=0.9")])


def test_expand_is_the_cartesian_product_first_axis_slowest():
    a, b = parse_axis("theta=0.9,0.99,0.999"), parse_axis("tracking.coarse_iters=20,40")
    pts = expand([a, b])
    assert len(pts) == 6 and len(set(pts)) == 6
    assert pts[0] == (("dynamics.theta", "0.9"), ("tracking.coarse_iters", "20"))
    assert pts[1] == (("dynamics.theta", "0.9"), ("tracking.coarse_iters", "40"))
    assert pts[-1] == (("dynamics.theta", "0.999"), ("tracking.coarse_iters", "40"))
    assert expand([]) == [()]


def test_cli_runs_every_point_of_every_sequence(tmp_path, monkeypatch):
    """Two sequences x 3 x 2 points -> 12 runs with the right --set lines, distinct folders;
    the table rows carry each run's numbers (engine replaced: no process is started)."""
    seen: list[RunSpec] = []

    def fake_local(specs, jobs=1, progress=None, timeout_s=None):
        seen.extend(specs)
        out = []
        for i, s in enumerate(specs):
            m = {"frames": 3, "trajectory": {"ate_rmse_cm": float(i), "ate_std_cm": i / 10},
                 "decisions": {"precision": 0.5, "recall": None}, "speed": {"fps": 2.0}}
            out.append(RunResult(s, 0, 1.0, metrics=m, n_frames=3))
        return out

    monkeypatch.setattr(runs, "run_local", fake_local)
    folder = tmp_path / "seq"
    folder.mkdir()
    out = tmp_path / "sw"
    rc = main(["sweep", "--dataset", "synthetic/moved_box", "--path", str(folder), "--grid", "theta=0.9,0.99,0.999",
               "--grid", "tracking.coarse_iters=20,40", "--set", "data.width=80", "--jobs", "3", "--out", str(out)])
    assert rc == 0 and len(seen) == 12
    assert len({s.out_dir for s in seen}) == 12
    assert [s.source for s in seen[:6]] == ["synthetic/moved_box"] * 6 and all(s.is_path for s in seen[6:])
    assert seen[7].overrides == ("data.width=80", "dynamics.theta=0.9", "tracking.coarse_iters=40")
    assert all(s.threads == max(1, runs.usable_cores() // 3) for s in seen)
    doc = json.loads((out / "sweep.json").read_text())
    assert [p["point"] for p in doc["points"][:2]] == [{"dynamics.theta": "0.9", "tracking.coarse_iters": "20"},
                                                       {"dynamics.theta": "0.9", "tracking.coarse_iters": "40"}]
    assert [p["ate_rmse_cm"] for p in doc["points"]] == [float(i) for i in range(12)]
    md = (out / "sweep.md").read_text()
    assert "| dynamics.theta | tracking.coarse_iters | ATE RMSE cm |" in md
    assert "| 0.999 | 40 | 11.00 | 1.10 | 0.50 | — | 2.000 | ok |" in md


def test_unknown_grid_key_and_bad_engine_use_exit_2_before_any_run(tmp_path, capsys, monkeypatch):
    assert main(["sweep", "--dataset", "synthetic/walking", "--grid", "tracking.coarse_iter=3",
                 "--out", str(tmp_path / "a")]) == 2
    assert "coarse_iters" in capsys.readouterr().err and not (tmp_path / "a").exists()
    assert main(["sweep", "--grid", "theta=0.5", "--out", str(tmp_path / "b")]) == 2
    assert "--dataset" in capsys.readouterr().err
    monkeypatch.setattr(runs, "ray_unavailable_reason", lambda: "ray is not importable (test)")
    assert main(["sweep", "--dataset", "synthetic/walking", "--engine", "ray", "--out", str(tmp_path / "c")]) == 2
    assert "ray is not importable (test)" in capsys.readouterr().err


def test_execute_reports_a_crash_and_a_missing_folder_without_raising(tmp_path):
    res = execute(RunSpec(str(tmp_path / "nowhere"), str(tmp_path / "o"), is_path=True))
    assert res.returncode == 2 and not res.ok and "nowhere" in res.error and res.metrics is None


# ----------------------------------------------------------------------------- real runs


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "seq"
    rc = main(sweep_args(out, "--jobs", "1", "--threads", "1"))
    return rc, out, json.loads((out / "sweep.json").read_text())


def test_a_failing_point_is_recorded_and_the_others_finish(sequential):
    rc, out, doc = sequential
    assert rc == 1
    by_theta = {p["point"]["dynamics.theta"]: p for p in doc["points"]}
    assert set(by_theta) == {"0.5", "0.9", "1.5"}
    bad = by_theta["1.5"]
    assert not bad["ok"] and bad["returncode"] == 2 and bad["ate_rmse_cm"] is None
    assert "dynamics.theta" in bad["error"] and "(0, 1)" in bad["error"]
    for theta in ("0.5", "0.9"):
        p = by_theta[theta]
        assert p["ok"] and p["frames"] == FRAMES
        m = json.loads((out / p["out_dir"] / "metrics.json").read_text())["metrics"]
        assert p["ate_rmse_cm"] == m["trajectory"]["ate_rmse_cm"]
        assert p["fps"] == m["speed"]["fps"]
        assert (p["precision"], p["recall"]) == (m["decisions"]["precision"], m["decisions"]["recall"])
        cfg = (out / p["out_dir"] / "config.yaml").read_text()
        assert f"theta: {theta}" in cfg
        assert "OMP_NUM_THREADS=1 gassidy run" in p["command"] and f"dynamics.theta={theta}" in p["command"]
    md = (out / "sweep.md").read_text()
    assert "failed: config key 'dynamics.theta'" in md and "2 of 3 points finished" in md


def test_parallel_local_engine_equals_sequential(sequential, tmp_path):
    _, seq_out, seq_doc = sequential
    out = tmp_path / "par"
    assert main(sweep_args(out, "--jobs", "2", "--threads", "1")) == 1
    par_doc = json.loads((out / "sweep.json").read_text())
    assert par_doc["jobs"] == 2
    keys = ("point", "ok", "frames", "ate_rmse_cm", "ate_std_cm", "precision", "recall", "error")
    assert [{k: p[k] for k in keys} for p in par_doc["points"]] == [{k: p[k] for k in keys} for p in seq_doc["points"]]
    for a, b in zip(seq_doc["points"], par_doc["points"]):
        if a["ok"]:
            assert (seq_out / a["out_dir"] / "trajectory.txt").read_text() == \
                (out / b["out_dir"] / "trajectory.txt").read_text()


@pytest.mark.skipif(ray_unavailable_reason() is not None, reason=str(ray_unavailable_reason()))
def test_ray_engine_on_a_local_instance_equals_the_local_engine(sequential, tmp_path):
    """`local_mode` is gone from Ray 2.x; a local Ray instance (no --address) is Ray's own
    single-machine mode. Same runs, same thread count -> the same numbers."""
    _, _, seq_doc = sequential
    out = tmp_path / "ray"
    assert main(sweep_args(out, "--engine", "ray", "--threads", "1", grid=["--grid", "theta=0.5,1.5"])) == 1
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["engine"] == "ray" and doc["address"] is None
    keys = ("point", "ok", "ate_rmse_cm", "ate_std_cm", "precision", "recall")
    local = {p["point"]["dynamics.theta"]: p for p in seq_doc["points"]}
    assert [{k: p[k] for k in keys} for p in doc["points"]] == [{k: local[t][k] for k in keys} for t in ("0.5", "1.5")]
    assert "(0, 1)" in doc["points"][1]["error"]
