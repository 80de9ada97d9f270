"""The `gassidy` command line: sub-commands wired up, config resolution, error exits."""
from __future__ import annotations

import json
import subprocess
import sys

import yaml

from app.cli import build_parser, main


def test_every_subcommand_is_registered():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert {"render-demo", "synth", "segment", "config"} <= set(sub.choices)


def test_config_resolves_inheritance_and_overrides(capsys):
    assert main(["config", "--config", "bonn", "--set", "dynamics.theta=0.99", "--set", "tracking.coarse_iters=20"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["dynamics"]["theta"] == 0.99
    assert cfg["tracking"]["coarse_iters"] == 20
    assert cfg["mapping"]["downsample_first"] == 64        # from bonn.yaml
    assert cfg["loss"]["lambda_lo"] == 0.88                # from base.yaml


def test_config_errors_exit_2_with_the_key_and_range(capsys):
    assert main(["config", "--set", "dynamics.theta=1.5"]) == 2
    err = capsys.readouterr().err
    assert "dynamics.theta" in err and "(0, 1)" in err and "Traceback" not in err
    assert main(["config", "--set", "tracking.coarse_iter=3"]) == 2
    assert "coarse_iters" in capsys.readouterr().err      # the suggestion
    assert main(["config", "--set", "loss.lambda_lo=0.97"]) == 2
    err = capsys.readouterr().err
    assert "lambda_lo" in err and "lambda_up" in err


def test_config_out_round_trips(tmp_path, capsys):
    out = tmp_path / "resolved.yaml"
    assert main(["config", "--set", "dynamics.theta=0.9", "--out", str(out)]) == 0
    assert main(["config", "--config", str(out)]) == 0
    assert yaml.safe_load(capsys.readouterr().out.split("\n", 1)[1])["dynamics"]["theta"] == 0.9


def test_render_demo_reproduces_its_input_frame(tmp_path, capsys):
    """Map from one frame's depth + colour, rendered back at that frame's pose."""
    out = tmp_path / "demo"
    assert main(["render-demo", "--out", str(out), "--width", "160", "--height", "120", "--subsample", "1"]) == 0
    res = json.loads((out / "render_demo.json").read_text())
    assert res["gaussians"] > 0.8 * 160 * 120              # one per valid pixel
    # The same pose reproduces the input (about 20.5 dB here: pixels without valid depth
    # have no Gaussian and render black); the next pose less well (the person moved and
    # disoccluded regions are empty), which shows the pose really changed.
    assert res["same_pose"]["psnr_db"] > 18.0
    assert res["same_pose"]["psnr_db"] > res["next_pose"]["psnr_db"]
    assert (out / "render_demo.png").stat().st_size > 0
    from gassidy_core.ply import load_ply

    assert len(load_ply(out / "map.ply")) == res["gaussians"]


def test_render_demo_reference_backend_via_set(tmp_path):
    out = tmp_path / "demo"
    assert main(["render-demo", "--out", str(out), "--width", "48", "--height", "36",
                 "--set", "render.backend=reference"]) == 0
    assert json.loads((out / "render_demo.json").read_text())["same_pose"]["backend"] == "reference"


def test_viewer_entry_point_answers_help():
    res = subprocess.run([sys.executable, "-m", "app.viewer", "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "gassidy-viewer" in res.stdout and "--port" in res.stdout
