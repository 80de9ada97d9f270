"""Bad input through the real `gassidy run`, end to end (docs/design.md §9).

One small sequence is written by `gassidy synth` per module, then copied and broken in one
way per case. Every case checks three things:

1. a message that names the file / frame / key and what is wrong;
2. the exit code: 2 (bad input, app/cli.py) where the run cannot go on, 0 where docs/design.md §9
   says it goes on, with the frame flagged in decisions.jsonl;
3. the outputs: every frame finished before the fault has its trajectory.txt and
   decisions.jsonl line, all lines complete and readable.

The dataset- and segmenter-level unit tests (tests/test_datasets.py,
tests/test_segmentation.py) check the loaders' errors one by one; this matrix checks what a
user of the command line sees for the same faults, and what is left in the output folder.
The last tests send SIGINT and SIGKILL to a `gassidy run` subprocess mid-run.
"""
from __future__ import annotations

import json
import logging
import math
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from fast_settings import FAST_ARGS, H, W

from app.cli import main
from gassidy_core.config import load_config
from gassidy_core.data.frame import Frame
from gassidy_core.ply import load_ply
from gassidy_core.slam import pipeline
from gassidy_core.slam.outputs import read_decisions, read_trajectory_lines

REPO = Path(__file__).resolve().parents[1]
N_SYNTH = 8


# ----------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def synth_src(tmp_path_factory) -> Path:
    """An 8-frame walking sequence (TUM layout + masks/) written by `gassidy synth`."""
    root = tmp_path_factory.mktemp("bad_input_src") / "walking"
    assert main(["synth", str(root), "--frames", str(N_SYNTH), "--width", str(W), "--height", str(H),
                 "--quiet"]) == 0
    return root


@pytest.fixture
def seq(synth_src, tmp_path) -> Path:
    """A private copy of the sequence, to break."""
    return Path(shutil.copytree(synth_src, tmp_path / "seq"))


def index_entries(root: Path, name: str) -> list[tuple[float, str]]:
    """(timestamp, relative file) of rgb.txt / depth.txt."""
    rows = [line.split() for line in (root / name).read_text().splitlines() if line and not line.startswith("#")]
    return [(float(t), f) for t, f in rows]


def rgb_file(root: Path, k: int) -> Path:
    return root / index_entries(root, "rgb.txt")[k][1]


def depth_file(root: Path, k: int) -> Path:
    return root / index_entries(root, "depth.txt")[k][1]


def mask_file(root: Path, k: int) -> Path:
    return root / "masks" / f"{rgb_file(root, k).stem}.png"


def rgb_stamps(root: Path) -> list[float]:
    return [t for t, _ in index_entries(root, "rgb.txt")]


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    """`gassidy run ARGS` in this process: (exit code, stdout, stderr)."""
    code = main(["run", *args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def read_outputs(out: Path) -> tuple[list[tuple[float, ...]], list[dict]]:
    """trajectory rows and decision records, checked line-complete and well-formed."""
    traj = read_trajectory_lines(out / "trajectory.txt")
    dec = read_decisions(out / "decisions.jsonl")
    assert traj.torn_line is None and dec.torn_line is None
    assert all(len(r) == 8 and all(math.isfinite(v) for v in r) for r in traj.records)
    return traj.records, dec.records


def assert_frames_kept(out: Path, stamps: list[float]) -> list[dict]:
    """Exactly the frames at ``stamps`` (in order) are in both line files; returns the decisions."""
    rows, decisions = read_outputs(out)
    assert [r[0] for r in rows] == pytest.approx(stamps, abs=1e-6)
    assert [d["timestamp"] for d in decisions] == pytest.approx(stamps, abs=1e-6)
    assert [d["frame"] for d in decisions] == list(range(len(stamps)))
    return decisions


def write_png(path: Path, image: np.ndarray) -> None:
    assert cv2.imwrite(str(path), image), path


# ----------------------------------------------------------------------------- 1. rejected before any frame
#
# breaker(seq, tmp_path) -> (extra arguments, the --out folder). Messages may use {seq} and {out}.


def _missing_folder(seq, tmp):
    return ["--path", str(tmp / "no_such_sequence")], tmp / "out"


def _missing_short_name(seq, tmp):
    (tmp / "data").mkdir()
    return ["--dataset", "tum/walk_xyz", "--data-root", str(tmp / "data")], tmp / "out"


def _unlink(name):
    def breaker(seq, tmp):
        (seq / name).unlink()
        return ["--path", str(seq)], tmp / "out"
    return breaker


def _depth_stamps_shifted(seq, tmp):
    # every depth stamp 1 s late: nothing lies within the 0.02 s association tolerance
    lines = [f"{t + 1.0:.6f} {f}" for t, f in index_entries(seq, "depth.txt")]
    (seq / "depth.txt").write_text("\n".join(lines) + "\n")
    return ["--path", str(seq)], tmp / "out"


def _masks_nowhere(seq, tmp):
    return ["--path", str(seq), "--masks", str(tmp / "no_masks")], tmp / "out"


def _config_file(text):
    def breaker(seq, tmp):
        cfg = tmp / "my.yaml"
        cfg.write_text(text.format(configs=REPO / "configs"))
        return ["--path", str(seq), "--config", str(cfg)], tmp / "out"
    return breaker


def _sets(*kv):
    def breaker(seq, tmp):
        return ["--path", str(seq), *[a for x in kv for a in ("--set", x)]], tmp / "out"
    return breaker


def _out_under_a_file(seq, tmp):
    # root ignores chmod, so a folder whose parent is a regular file is what cannot be made
    (tmp / "a_file").write_text("x")
    return ["--path", str(seq)], tmp / "a_file" / "out"


def _out_is_a_file(seq, tmp):
    (tmp / "out").write_text("x")
    return ["--path", str(seq)], tmp / "out"


REJECTED = [
    pytest.param(_missing_folder, ["dataset folder not found", "no_such_sequence", "rgb.txt, depth.txt",
                                   "Download page"], id="missing-folder"),
    pytest.param(_missing_short_name, ["dataset folder not found", "rgbd_dataset_freiburg3_walking_xyz",
                                       "looked at"], id="missing-short-name-folder"),
    pytest.param(_unlink("rgb.txt"), ["{seq}", "rgb.txt not found", "Expected layout"], id="missing-rgb-txt"),
    pytest.param(_unlink("depth.txt"), ["{seq}", "depth.txt not found", "Expected layout"],
                 id="missing-depth-txt"),
    pytest.param(_depth_stamps_shifted, ["timestamps do not associate", "{seq}/rgb.txt", "{seq}/depth.txt",
                                         "0.02 s"], id="no-timestamp-associates"),
    pytest.param(_masks_nowhere, ["mask folder", "no_masks", "does not exist"], id="mask-folder-missing"),
    pytest.param(_unlink("masks/instances.json"), ["mask folder {seq}/masks has 8 mask PNG(s) but no instances.json"],
                 id="mask-folder-without-instances-json"),
    pytest.param(_config_file("inherit_from: {configs}/synthetic.yaml\ntracking:\n  coarse_iter: 3\n"),
                 ["unknown config key 'tracking.coarse_iter'", "my.yaml", "did you mean 'coarse_iters'"],
                 id="config-file-unknown-key"),
    pytest.param(_config_file("trackin:\n  coarse_iters: 3\n"),
                 ["unknown config section 'trackin'", "my.yaml", "did you mean 'tracking'"],
                 id="config-file-unknown-section"),
    pytest.param(_sets("dynamics.theta=1.5"), ["dynamics.theta", "1.5 is out of range", "(0, 1)"],
                 id="theta-above-1"),
    pytest.param(_sets("dynamics.theta=1"), ["dynamics.theta", "out of range", "(0, 1)"], id="theta-equal-1"),
    pytest.param(_sets("dynamics.theta=0"), ["dynamics.theta", "out of range", "(0, 1)"], id="theta-equal-0"),
    pytest.param(_sets("dynamics.theta=-0.2"), ["dynamics.theta", "out of range", "(0, 1)"],
                 id="theta-negative"),
    pytest.param(_sets("loss.lambda_lo=0.96", "loss.lambda_up=0.9"),
                 ["'loss.lambda_lo' = 0.96 must be <= 'loss.lambda_up' = 0.9"], id="lambda-lo-above-up"),
    pytest.param(_sets("loss.lambda_up=1.2"), ["loss.lambda_up", "out of range"], id="lambda-up-above-1"),
    pytest.param(_out_under_a_file, ["output folder {out}", "not writable"], id="out-parent-is-a-file"),
    pytest.param(_out_is_a_file, ["output folder {out}", "not writable"], id="out-is-a-file"),
]


@pytest.mark.parametrize("breaker, says", REJECTED)
def test_bad_input_is_rejected_before_any_frame(breaker, says, seq, tmp_path, capsys):
    args, out = breaker(seq, tmp_path)
    code, _, err = run_cli([*args, *FAST_ARGS, "--quiet", "--out", str(out)], capsys)
    assert code == 2, err
    assert err.startswith("gassidy run: error: ") and "Traceback" not in err
    for text in says:
        assert text.format(seq=seq, out=out) in err, f"{text!r} not in {err!r}"
    assert not out.is_dir()     # rejected at load: no output folder was started


# ----------------------------------------------------------------------------- 2. a fault mid-sequence ends the run
#
# Frame BAD's files are broken; frames 0..BAD-1 must be in the outputs, the message names the file.

BAD = 3


def _depth_8bit(seq):
    write_png(depth_file(seq, BAD), np.full((H, W), 100, np.uint8))
    return depth_file(seq, BAD), ["depth must be a single-channel 16-bit PNG", "uint8 with 1 channel"]


def _depth_rgb(seq):
    write_png(depth_file(seq, BAD), np.full((H, W, 3), 5000, np.uint16))
    return depth_file(seq, BAD), ["depth must be a single-channel 16-bit PNG", "uint16 with 3 channel"]


def _depth_corrupt(seq):
    depth_file(seq, BAD).write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)   # a PNG signature, then garbage
    return depth_file(seq, BAD), ["depth image cannot be decoded"]


def _rgb_truncated(seq):
    # a real PNG cut in half (a copy interrupted mid-file); tests/test_pipeline.py covers "not a PNG at all"
    data = rgb_file(seq, BAD).read_bytes()
    rgb_file(seq, BAD).write_bytes(data[: len(data) // 2])
    return rgb_file(seq, BAD), ["rgb image cannot be decoded"]


def _depth_wrong_size(seq):
    write_png(depth_file(seq, BAD), np.full((H // 2, W // 2), 5000, np.uint16))
    return depth_file(seq, BAD), ["rgb/depth size mismatch", f"is {W}x{H}", f"is {W // 2}x{H // 2}"]


MID_RUN_FATAL = [
    pytest.param(_depth_8bit, id="depth-8bit"),
    pytest.param(_depth_rgb, id="depth-3-channel"),
    pytest.param(_depth_corrupt, id="depth-corrupt-png"),
    pytest.param(_rgb_truncated, id="rgb-truncated-png"),
    pytest.param(_depth_wrong_size, id="depth-wrong-size"),
]


@pytest.mark.parametrize("breaker", MID_RUN_FATAL)
def test_unreadable_frame_ends_the_run_keeping_every_finished_frame(breaker, seq, tmp_path, capsys):
    bad_file, says = breaker(seq)
    out = tmp_path / "out"
    code, _, err = run_cli(["--path", str(seq), *FAST_ARGS, "--frames", str(BAD + 2), "--quiet",
                            "--out", str(out)], capsys)
    assert code == 2, err
    assert "Traceback" not in err and str(bad_file) in err
    for text in says:
        assert text in err, f"{text!r} not in {err!r}"
    assert f"after {BAD} of {BAD + 2} frames" in err and str(out) in err
    assert_frames_kept(out, rgb_stamps(seq)[:BAD])
    payload = json.loads((out / "metrics.json").read_text())
    assert payload["n_frames"] == BAD and str(bad_file) in payload["error"] and payload["interrupted"] is False
    assert len(load_ply(out / "map.ply")) > 0


# ----------------------------------------------------------------------------- 3. the run goes on
#
# breaker(seq, tmp_path) -> extra arguments. check(seq, decisions, log_text) asserts the flag / message.

N_RUN = 4   # frames per run: enough for a fault in the middle and frames after it


def _zero_depth_at(k):
    def breaker(seq, tmp):
        write_png(depth_file(seq, k), np.zeros((H, W), np.uint16))
        return []
    return breaker


def _check_no_valid_depth_at(k):
    def check(seq, decisions, log_text):
        assert [("no_valid_depth" in d["flags"]) for d in decisions] == [i == k for i in range(N_RUN)]
        assert decisions[k]["lambda"] == 1.0       # colour only
        assert all(d["lambda"] < 1.0 for i, d in enumerate(decisions) if i != k)
        assert f"frame {k} ({rgb_file(seq, k).stem}): no valid depth" in log_text
    return check


def _depth_stamp_late(seq, tmp):
    # frame 2's depth 0.05 s late: beyond the 0.02 s tolerance, so that rgb/depth pair is dropped
    entries = index_entries(seq, "depth.txt")
    t, f = entries[2]
    entries[2] = (t + 0.05, f)
    (seq / "depth.txt").write_text("".join(f"{t:.6f} {f}\n" for t, f in entries))
    return []


def _check_gap(seq, decisions, log_text):
    assert "1 rgb and 1 depth entries have no partner within 0.020 s" in log_text
    assert str(rgb_file(seq, 2).relative_to(seq)) in log_text   # the frame that is dropped is named


def _depth_file_missing(seq, tmp):
    depth_file(seq, 2).unlink()
    return []


def _check_missing_file(seq, decisions, log_text):
    assert "1 of 8 frames dropped: image file missing" in log_text and str(depth_file(seq, 2)) in log_text


def _mask_at_1(image_fn):
    def breaker(seq, tmp):
        write_png(mask_file(seq, 1), image_fn(cv2.imread(str(mask_file(seq, 1)), cv2.IMREAD_UNCHANGED)))
        return []
    return breaker


def _unknown_id(mask: np.ndarray) -> np.ndarray:
    mask = mask.copy()
    mask[:4, :4] = 7            # instances.json lists 1 and 2 only
    return mask


def _wrong_aspect_mask(seq, tmp):
    # processed at 32x24 the masks are resized to the frame; a 40x40 mask belongs to other images
    m = np.zeros((40, 40), np.uint16)
    m[:20] = 1
    write_png(mask_file(seq, 1), m)
    return ["--set", "data.width=32", "--set", "data.height=24"]


def _check_segmenter_failed_at_1(*says):
    def check(seq, decisions, log_text):
        assert [("segmenter_failed" in d["flags"]) for d in decisions] == [i == 1 for i in range(N_RUN)]
        assert [sorted(o["id"] for o in d["objects"]) for d in decisions] == [[1, 2], [], [1, 2], [1, 2]]
        assert f"frame 1 ({rgb_file(seq, 1).stem}): segmenter failed" in log_text
        assert str(mask_file(seq, 1)) in log_text
        for text in says:
            assert text in log_text, f"{text!r} not in {log_text!r}"
    return check


def _empty_mask_folder(seq, tmp):
    (tmp / "empty_masks").mkdir()
    return ["--masks", str(tmp / "empty_masks")]


def _check_empty_masks(seq, decisions, log_text):
    assert all(d["objects"] == [] and "segmenter_failed" not in d["flags"] for d in decisions)
    assert "empty_masks holds no mask PNG: no frame will have objects" in log_text


GOES_ON = [
    # breaker, index of the frame dropped (None: all kept), check
    pytest.param(_zero_depth_at(2), None, _check_no_valid_depth_at(2), id="all-zero-depth-frame"),
    pytest.param(_depth_stamp_late, 2, _check_gap, id="timestamp-gap-over-tolerance"),
    pytest.param(_depth_file_missing, 2, _check_missing_file, id="depth-file-missing"),
    pytest.param(_mask_at_1(lambda m: np.ones((H // 2, W // 2), np.uint16)), None,
                 _check_segmenter_failed_at_1(f"mask is {W // 2}x{H // 2} (WxH) but frame"), id="mask-wrong-size"),
    pytest.param(_wrong_aspect_mask, None, _check_segmenter_failed_at_1("mask is 40x40 (WxH), not the aspect ratio"),
                 id="mask-wrong-aspect-when-resized"),
    pytest.param(_mask_at_1(_unknown_id), None, _check_segmenter_failed_at_1("instance id(s) 7 not listed in"),
                 id="mask-unknown-class-id"),
    pytest.param(_empty_mask_folder, None, _check_empty_masks, id="empty-mask-folder"),
]


@pytest.mark.parametrize("breaker, dropped, check", GOES_ON)
def test_recoverable_fault_is_flagged_and_the_run_goes_on(breaker, dropped, check, seq, tmp_path, capsys, caplog):
    extra = breaker(seq, tmp_path)
    out = tmp_path / "out"
    with caplog.at_level(logging.WARNING):
        code, stdout, err = run_cli(["--path", str(seq), *FAST_ARGS, "--frames", str(N_RUN), "--quiet",
                                     "--out", str(out), *extra], capsys)
    assert code == 0, err
    assert "Traceback" not in err and f"done: {N_RUN} frames" in stdout
    stamps = [t for k, t in enumerate(rgb_stamps(seq)) if k != dropped][:N_RUN]
    decisions = assert_frames_kept(out, stamps)
    check(seq, decisions, caplog.text)
    payload = json.loads((out / "metrics.json").read_text())
    assert (payload["n_frames"], payload["error"], payload["interrupted"]) == (N_RUN, None, False)
    flags = [f for d in decisions for f in d["flags"] if f in ("no_valid_depth", "segmenter_failed")]
    assert payload["metrics"]["flags"].get("no_valid_depth", 0) == flags.count("no_valid_depth")
    assert payload["metrics"]["flags"].get("segmenter_failed", 0) == flags.count("segmenter_failed")


def test_first_frame_without_depth_still_builds_a_map(seq, tmp_path, capsys, caplog):
    write_png(depth_file(seq, 0), np.zeros((H, W), np.uint16))
    out = tmp_path / "out"
    code, _, err = run_cli(["--path", str(seq), *FAST_ARGS, "--frames", str(N_RUN), "--quiet",
                            "--out", str(out)], capsys)
    assert code == 0, err
    decisions = assert_frames_kept(out, rgb_stamps(seq)[:N_RUN])
    assert "no_valid_depth" in decisions[0]["flags"]
    assert len(load_ply(out / "map.ply")) > 0          # the map was seeded from a frame with depth
    assert [d["keyframe"] for d in decisions[:2]] == [False, True]   # ... the next one, frame 1


# ----------------------------------------------------------------------------- 4. NaN depth
#
# The TUM/BONN loaders read 16-bit PNGs, which cannot hold NaN (read_depth turns non-finite
# values into 0 anyway). A Dataset of the user's own may hand NaN to the pipeline, so NaN is
# injected through the Dataset API: the real TUM loader, with frame 1 half NaN and frame 2
# all NaN, driven by the real `gassidy run`.


def _inject_nan(frame: Frame) -> Frame:
    if frame.index == 1:
        frame.depth_m[:, : frame.depth_m.shape[1] // 2] = np.nan
    elif frame.index == 2:
        frame.depth_m[:] = np.nan
    return frame


def test_nan_depth_from_a_dataset_counts_as_invalid(seq, tmp_path, capsys, caplog, monkeypatch):
    opened = []

    def dataset_with_nan(*args, **kwargs):
        ds = real_open(*args, **kwargs)
        load = ds._load_raw
        ds._load_raw = lambda raw_index: _inject_nan(load(raw_index))
        opened.append(ds)
        return ds

    real_open = pipeline.dataset_from_config
    monkeypatch.setattr(pipeline, "dataset_from_config", dataset_with_nan)
    out = tmp_path / "out"
    with caplog.at_level(logging.WARNING):
        code, _, err = run_cli(["--path", str(seq), *FAST_ARGS, "--frames", str(N_RUN), "--quiet",
                                "--out", str(out)], capsys)
    assert code == 0 and opened, err
    decisions = assert_frames_kept(out, rgb_stamps(seq)[:N_RUN])   # NaN reached no pose: all lines finite
    assert [("no_valid_depth" in d["flags"]) for d in decisions] == [False, False, True, False]
    assert f"frame 2 ({rgb_file(seq, 2).stem}): no valid depth" in caplog.text
    # lambda_a = lo + (up - lo) * r with NaN and 0 both invalid (docs/design.md §2, §4), from the frame itself
    loss = load_config(out / "config.yaml").loss
    lo, up = loss.lambda_lo, loss.lambda_up
    depth = opened[0][1].depth_m
    r = float(np.mean(~(np.isfinite(depth) & (depth > 0))))
    assert 0.5 <= r < 1.0
    assert decisions[1]["lambda"] == pytest.approx(lo + (up - lo) * r)
    assert decisions[2]["lambda"] == 1.0
    json.loads((out / "metrics.json").read_text())      # strict JSON: no NaN leaked into the metrics


# ----------------------------------------------------------------------------- 5. what a terminal shows


def test_recoverable_faults_reach_stderr_without_any_logging_setup(seq, tmp_path):
    """In-process runs see warnings through pytest's log capture; a real terminal has no
    handler configured, so check in a subprocess that the warnings are printed."""
    write_png(depth_file(seq, 1), np.zeros((H, W), np.uint16))
    write_png(mask_file(seq, 2), _unknown_id(cv2.imread(str(mask_file(seq, 2)), cv2.IMREAD_UNCHANGED)))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "app.cli", "run", "--path", str(seq), *FAST_ARGS, "--frames", "3",
                           "--quiet", "--out", str(out)], check=False, cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert f"frame 1 ({rgb_file(seq, 1).stem}): no valid depth" in proc.stderr
    assert f"frame 2 ({rgb_file(seq, 2).stem}): segmenter failed" in proc.stderr
    assert "instance id(s) 7" in proc.stderr and "Traceback" not in proc.stderr
    decisions = assert_frames_kept(out, rgb_stamps(seq)[:3])
    assert [("no_valid_depth" in d["flags"], "segmenter_failed" in d["flags"]) for d in decisions] == \
        [(False, False), (True, False), (False, True)]


# ----------------------------------------------------------------------------- 6. kill mid-run


def _wait_for_lines(path: Path, n: int, proc: subprocess.Popen, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.is_file() and path.read_bytes().count(b"\n") >= n:
            return
        if proc.poll() is not None:
            pytest.fail(f"gassidy run ended (code {proc.returncode}) before {n} frames: {proc.stderr.read()}")
        time.sleep(0.05)
    pytest.fail(f"no {n} lines in {path} after {timeout_s} s")


@contextmanager
def _sigint_not_ignored():
    """A shell that starts a job in the background may set SIGINT to "ignore", which exec
    passes on to children, and Python only turns SIGINT into KeyboardInterrupt when it is
    not ignored. A handler of ours is reset to the default at exec, so install one while
    the child starts (this thread is pytest's main thread, where signal.signal works)."""
    if signal.getsignal(signal.SIGINT) != signal.SIG_IGN:
        yield
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["SIGINT", "SIGTERM", "SIGKILL"])
def test_a_killed_run_leaves_readable_line_complete_outputs(sig, tmp_path):
    out = tmp_path / "out"
    # 40 frames: far more than are done when the signal arrives
    with _sigint_not_ignored():
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "run", "--dataset", "synthetic/walking", "--frames", "40",
             *FAST_ARGS, "--quiet", "--out", str(out)],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_lines(out / "decisions.jsonl", 2, proc, timeout_s=90)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    rows, decisions = read_outputs(out)
    n = len(decisions)
    assert 2 <= n < 40
    assert [d["frame"] for d in decisions] == list(range(n))
    # the decision line of a frame is written just before its trajectory line, so a signal between
    # the two can leave the last decision without its pose; never a pose without its decision
    assert n - 1 <= len(rows) <= n
    assert [r[0] for r in rows] == pytest.approx([d["timestamp"] for d in decisions[:len(rows)]], abs=1e-6)
    if sig in (signal.SIGINT, signal.SIGTERM):        # both end cleanly after the current frame
        assert proc.returncode == (130 if sig == signal.SIGINT else 143), stderr
        assert "Traceback" not in stderr and stdout.startswith("interrupted: ")
        payload = json.loads((out / "metrics.json").read_text())
        assert payload["interrupted"] is True and payload["error"] is None and payload["n_frames"] == n
        assert (out / "map.ply").is_file()
    else:
        assert proc.returncode == -signal.SIGKILL
        assert not (out / "metrics.json").exists()      # nothing ran after the kill; the line files are all there is
