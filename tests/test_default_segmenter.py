"""The default segmenter (``--seg-model auto``): where it looks for a model and in which
order, the mask cache (made once, reused while it matches, made again when not, never
half-written, in the user cache when the sequence folder is read-only), what it says when
nothing can be had (the terminal and the viewer's banner), and, when ../shared holds the
real crowd slice and model, people's masks from a real run of it.

Models here are empty placeholder files (discovery never loads one); the passes use a
stand-in segmenter, except in the last test."""
from __future__ import annotations

import json
import os
import shutil
import stat
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from fast_settings import FAST, H, W

from app.viewer.panels import segmentation_banner
from app.viewer.session import SlamSession
from gassidy_core.config import load_config
from gassidy_core.segmentation import auto, models
from gassidy_core.segmentation.base import Instance, Segmenter
from gassidy_core.segmentation.mask_cache import RECORD_FILE, read_record, user_cache_dir
from gassidy_core.slam.events import RunFinished, RunStarted
from gassidy_core.slam.pipeline import dataset_from_config

from shared_material import SHARED
CROWD = SHARED / "data" / "rgbd_bonn_crowd"
MODELS = SHARED / "models"
MODEL = MODELS / "yolov8n_320_quant_pc_ii_seg_coco-st.tflite"


@pytest.fixture
def env(tmp_path, monkeypatch):
    """No model anywhere, a private cache, runtimes as on this machine unless a test says."""
    monkeypatch.delenv("GASSIDY_MODELS", raising=False)
    monkeypatch.setenv("GASSIDY_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("GASSIDY_OFFLINE", "1")
    monkeypatch.setattr(models, "_ultralytics_weights_dir", lambda: None)
    return tmp_path


def touch(path: Path, text: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def runtimes(monkeypatch, *, litert: bool = True, ultralytics: bool = True) -> None:
    have = {"ai_edge_litert": litert, "ultralytics": ultralytics}
    monkeypatch.setattr(models, "_has_module", lambda name: have.get(name, False))


# ----------------------------------------------------------------------------- discovery


def test_cache_root_follows_gassidy_cache_then_xdg_then_home(monkeypatch, tmp_path):
    monkeypatch.setenv("GASSIDY_CACHE", str(tmp_path / "g"))
    assert models.models_dir() == tmp_path / "g" / "models"
    monkeypatch.delenv("GASSIDY_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert models.models_dir() == tmp_path / "xdg" / "gassidy" / "models"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert models.models_dir() == tmp_path / "home" / ".cache" / "gassidy" / "models"
    assert user_cache_dir(tmp_path / "seq").parent == tmp_path / "home" / ".cache" / "gassidy" / "masks"


def test_discovery_order_env_folder_then_cache_then_ultralytics(env, monkeypatch):
    runtimes(monkeypatch)
    mine = env / "mine"
    touch(mine / "zz_seg.tflite")
    touch(mine / "b.tflite")
    touch(mine / "a-seg.onnx")
    touch(mine / "yolov8n.pt")              # detection only: no "seg" in the name, not taken
    touch(mine / "notes.txt")
    touch(env / "cache" / "models" / "yolo11n-seg.pt")
    weights = env / "weights"
    touch(weights / "yolov8n-seg.pt")
    monkeypatch.setattr(models, "_ultralytics_weights_dir", lambda: weights)
    monkeypatch.setenv("GASSIDY_MODELS", str(mine))
    found = models.find_models()
    assert [p.name for p in found.candidates] == [
        "a-seg.onnx", "zz_seg.tflite", "b.tflite",      # $GASSIDY_MODELS: "seg" names first, then by name
        "yolo11n-seg.pt",                               # the cache's models/
        "yolov8n-seg.pt"]                               # ultralytics' weights_dir
    assert len(found.looked) == 3 and str(mine) in found.looked[0]
    # A file in $GASSIDY_MODELS comes before everything else, whatever its name.
    monkeypatch.setenv("GASSIDY_MODELS", str(mine / "b.tflite"))
    assert models.find_models().candidates[0] == mine / "b.tflite"


def test_a_models_folder_beside_the_data_is_found_after_the_cache(env, monkeypatch):
    """shared/data/<sequence> + shared/models/: the model is found with no variable set."""
    runtimes(monkeypatch)
    seq = env / "shared" / "data" / "rgbd_bonn_crowd"
    seq.mkdir(parents=True)
    touch(env / "shared" / "models" / "y-seg.tflite")        # beside the data root
    touch(env / "shared" / "data" / "models" / "x.tflite")   # inside the data root: first
    touch(env / "cache" / "models" / "c.tflite")             # the user cache comes before both
    assert [p.name for p in models.find_models(seq).candidates] == ["c.tflite", "x.tflite", "y-seg.tflite"]
    assert [p.name for p in models.find_models().candidates] == ["c.tflite"]   # no sequence: rule 3 off
    monkeypatch.setenv("GASSIDY_MODELS", str(env / "nowhere"))
    assert auto.resolve_auto_model(seq)[0].name == "c.tflite"


def test_a_model_without_its_runtime_is_passed_over_with_the_reason(env, monkeypatch):
    runtimes(monkeypatch, litert=False, ultralytics=False)
    touch(env / "cache" / "models" / "m.tflite")
    touch(env / "cache" / "models" / "yolov8n-seg.pt")
    found = models.find_models()
    assert found.candidates == []
    assert any("m.tflite" in s and "[litert]" in s for s in found.skipped)
    assert any("yolov8n-seg.pt" in s and "[yolo]" in s for s in found.skipped)
    assert "ultralytics is not installed" in found.looked[-1]
    runtimes(monkeypatch, litert=True, ultralytics=False)
    assert [p.name for p in models.find_models().candidates] == ["m.tflite"]


def test_fetching_is_off_without_ultralytics_and_offline(env, monkeypatch):
    path, why = models.fetch_ultralytics_default()
    assert path is None and "not installed" in why
    monkeypatch.setattr(models, "_ultralytics_weights_dir", lambda: env / "weights")
    path, why = models.fetch_ultralytics_default()
    assert path is None and "GASSIDY_OFFLINE" in why


def test_a_failing_fetch_is_a_reason_not_an_error(env, monkeypatch):
    import sys

    def offline(path):
        raise ConnectionError("no network")

    monkeypatch.delenv("GASSIDY_OFFLINE")
    monkeypatch.setattr(models, "_ultralytics_weights_dir", lambda: env / "weights")
    monkeypatch.setitem(sys.modules, "ultralytics", SimpleNamespace())
    monkeypatch.setitem(sys.modules, "ultralytics.utils", SimpleNamespace())
    monkeypatch.setitem(sys.modules, "ultralytics.utils.downloads", SimpleNamespace(attempt_download_asset=offline))
    path, why = models.fetch_ultralytics_default()
    assert path is None and "ConnectionError: no network" in why


# ----------------------------------------------------------------------------- a sequence


@pytest.fixture(scope="module")
def synth_seq(tmp_path_factory) -> Path:
    """A 4-frame sequence folder (TUM layout, from `gassidy synth`), without its masks/."""
    from app.cli import main as gassidy_main

    seq = tmp_path_factory.mktemp("auto_seq") / "walking"
    assert gassidy_main(["synth", str(seq), "--frames", "4", "--width", str(W), "--height", str(H), "--quiet"]) == 0
    shutil.rmtree(seq / "masks")
    return seq


@pytest.fixture
def seq(synth_seq, tmp_path) -> Path:
    copy = tmp_path / "walking"
    shutil.copytree(synth_seq, copy)
    return copy


def open_seq(path: Path, frames: int = 0):
    cfg = load_config("synthetic", FAST + [f"data.max_frames={frames}"])
    return dataset_from_config(path, cfg, is_path=True)


class BoxSegmenter(Segmenter):
    """One "person" box per frame; ``fail_at``: raise on that frame (a pass cut short)."""

    def __init__(self, log: list, fail_at: int | None = None) -> None:
        self.log, self.fail_at = log, fail_at

    def segment(self, frame) -> list[Instance]:
        if self.fail_at is not None and len(self.log) == self.fail_at:
            raise RuntimeError("interrupted")
        self.log.append(frame.stem)
        mask = np.zeros(frame.rgb.shape[:2], bool)
        mask[2:10, 3:12] = True
        return [Instance(1, "person", 0.9, mask)]


@pytest.fixture
def fake_model(env, monkeypatch):
    """A placeholder model in $GASSIDY_MODELS; building it gives a BoxSegmenter whose calls land in .calls."""
    runtimes(monkeypatch)
    model = touch(env / "my_models" / "yolo-seg.tflite")
    monkeypatch.setenv("GASSIDY_MODELS", str(model))
    state = SimpleNamespace(path=model, calls=[], fail_at=None)

    def make(seg_model=None, masks_dir=None, **kw):
        if masks_dir:
            from gassidy_core.segmentation.mask_folder import MaskFolderSegmenter
            return MaskFolderSegmenter(masks_dir, resize_to_frame=kw.get("resize_masks", False))
        return BoxSegmenter(state.calls, state.fail_at)

    monkeypatch.setattr(auto, "make_segmenter", make)
    return state


def test_auto_with_no_model_runs_without_objects_and_says_where_it_looked(env, seq):
    ds = open_seq(seq, 2)
    segmenter, choice = auto.choose_segmenter(ds)
    assert segmenter is None and choice.kind == "none" and not choice.has_objects
    assert "$GASSIDY_MODELS (not set)" in choice.warning
    assert str(env / "cache" / "models") in choice.warning
    assert "ultralytics" in choice.warning and "yolov8n-seg.pt" in choice.warning and "[litert]" in choice.warning
    assert choice.fix == f"gassidy segment --path {seq} --seg-model FILE" and choice.fix in choice.warning
    # On purpose: no warning.
    segmenter, choice = auto.choose_segmenter(ds, seg_model="none")
    assert segmenter is None and choice.kind == "off" and not choice.warning
    # A run that uses no objects (the baseline without labels) runs no pass and warns of nothing.
    assert auto.choose_segmenter(ds, wanted=False)[1].kind == "off"


def test_synthetic_scenes_and_a_users_masks_folder_win_over_auto(env, fake_model, synth_seq, tmp_path):
    from gassidy_core.data.registry import open_dataset

    named = open_dataset("synthetic/moved_box", n_frames=2, width=W, height=H)
    assert auto.choose_segmenter(named)[1].kind == "ground_truth"
    seq = tmp_path / "with_masks"
    shutil.copytree(synth_seq, seq)
    (seq / "masks").mkdir()
    (seq / "masks" / "instances.json").write_text("{}")
    segmenter, choice = auto.choose_segmenter(open_seq(seq, 2))
    assert choice.kind == "mask_folder" and str(seq / "masks") in choice.detail
    assert fake_model.calls == []


def test_the_cache_is_made_once_reused_and_made_again_when_the_model_changes(env, fake_model, seq):
    segmenter, choice = auto.choose_segmenter(open_seq(seq, 3))
    assert choice.kind == "cache" and "ahead of SLAM" in choice.detail
    assert len(fake_model.calls) == 3
    rec = read_record(seq / "masks")                     # a writable folder: the sequence's own masks/
    assert rec["n_frames"] == 3 and rec["model"]["path"] == str(fake_model.path.resolve())
    frame = open_seq(seq, 3)[1]
    got = segmenter.segment(frame)
    assert [(i.id, i.class_name) for i in got] == [(1, "person")] and got[0].mask.shape == (H, W)
    # The same frames, or fewer: reused, nothing segmented.
    for frames in (3, 2):
        assert auto.choose_segmenter(open_seq(seq, frames))[1].kind == "cache"
    assert len(fake_model.calls) == 3
    # More frames than the cache holds: made again, over all of them.
    auto.choose_segmenter(open_seq(seq, 4))
    assert len(fake_model.calls) == 3 + 4 and read_record(seq / "masks")["n_frames"] == 4
    # The model file changed: made again.
    fake_model.path.write_text("new weights")
    auto.choose_segmenter(open_seq(seq, 4))
    assert len(fake_model.calls) == 7 + 4
    # Other options (a class filter): made again.
    auto.choose_segmenter(open_seq(seq, 4), classes="person")
    assert len(fake_model.calls) == 11 + 4
    assert not [p for p in seq.iterdir() if p.name.startswith(".masks-")]   # no leftovers


def test_a_cache_made_by_another_association_is_made_again(env, fake_model, seq):
    """The record of a model whose ids come from the association names its version and
    parameters; a record without them (made before they were recorded) or with others is
    stale."""
    from gassidy_core.segmentation.association import ASSOCIATION_VERSION

    auto.choose_segmenter(open_seq(seq, 3))
    assert len(fake_model.calls) == 3
    path = seq / "masks" / RECORD_FILE
    rec = json.loads(path.read_text())
    assert rec["options"]["association"]["version"] == ASSOCIATION_VERSION
    assert auto.choose_segmenter(open_seq(seq, 3))[1].kind == "cache" and len(fake_model.calls) == 3
    del rec["options"]["association"]                    # as an earlier association wrote it
    path.write_text(json.dumps(rec))
    assert auto.choose_segmenter(open_seq(seq, 3))[1].kind == "cache"
    assert len(fake_model.calls) == 6 and "association" in read_record(seq / "masks")["options"]
    rec = json.loads(path.read_text())
    rec["options"]["association"]["version"] = ASSOCIATION_VERSION - 1
    path.write_text(json.dumps(rec))
    auto.choose_segmenter(open_seq(seq, 3))
    assert len(fake_model.calls) == 9
    # Other association parameters: made again too.
    auto.choose_segmenter(open_seq(seq, 3), max_age=10)
    assert len(fake_model.calls) == 12
    assert read_record(seq / "masks")["options"]["association"]["max_age"] == 10


def test_an_interrupted_pass_leaves_nothing_that_looks_complete(env, fake_model, seq):
    fake_model.fail_at = 2
    segmenter, choice = auto.choose_segmenter(open_seq(seq, 4))
    assert segmenter is None and choice.kind == "none"
    assert "interrupted" in choice.warning and str(fake_model.path) in choice.warning
    assert not (seq / "masks").exists() and not [p for p in seq.iterdir() if p.name.startswith(".masks")]
    fake_model.fail_at, fake_model.calls[:] = None, []
    assert auto.choose_segmenter(open_seq(seq, 4))[1].kind == "cache" and len(fake_model.calls) == 4


def test_a_read_only_sequence_gets_its_masks_in_the_user_cache(env, fake_model, seq):
    mode = seq.stat().st_mode
    seq.chmod(stat.S_IRUSR | stat.S_IXUSR | stat.S_IRGRP | stat.S_IXGRP)
    try:
        segmenter, choice = auto.choose_segmenter(open_seq(seq, 2))
        where = user_cache_dir(seq)
        assert where.parent == env / "cache" / "masks" and where.name.startswith("walking-")
        assert choice.kind == "cache" and str(where) in choice.detail and "read-only" in choice.detail
        assert (where / RECORD_FILE).is_file() and not (seq / "masks").exists()
        assert auto.choose_segmenter(open_seq(seq, 2))[1].kind == "cache" and len(fake_model.calls) == 2
        # Masks a user wrote there (`gassidy segment` on a read-only folder) are theirs: used as they are.
        (where / RECORD_FILE).unlink()
        assert auto.choose_segmenter(open_seq(seq, 2))[1].kind == "mask_folder"
    finally:
        seq.chmod(mode)


def test_masks_of_a_model_that_is_gone_are_used_rather_than_none(env, fake_model, seq, monkeypatch):
    auto.choose_segmenter(open_seq(seq, 2))
    monkeypatch.delenv("GASSIDY_MODELS")
    segmenter, choice = auto.choose_segmenter(open_seq(seq, 2))
    assert choice.kind == "cache" and "earlier" in choice.detail and segmenter is not None


def test_segment_command_auto_names_the_places_when_there_is_no_model(env, seq, capsys):
    from app.cli import main as gassidy_main

    assert gassidy_main(["segment", "--path", str(seq), "--seg-model", "auto"]) == 2
    err = capsys.readouterr().err
    assert "GASSIDY_MODELS" in err and "ultralytics" in err and err.count("\n") == 1


# ----------------------------------------------------------------------------- to the viewer


class OpenerWithChoice:
    """What SourceOpener offers the session: a choice after each call, a progress hook
    (called twice here; ``seen``: the session's status text at each call)."""

    def __init__(self, choice) -> None:
        self.choice_to_give, self.choice, self.progress, self.seen = choice, None, None, []
        self.session: SlamSession | None = None

    def __call__(self, cfg):
        for i in (1, 2):
            self.progress(i, 2)
            self.seen.append(self.session.preparing)
        self.choice = self.choice_to_give
        return SimpleNamespace(name="fake"), None


def quick_run(dataset, segmenter, cfg, out_dir, *, bus, control, **kw):
    bus.publish(RunStarted({}, "fake", 0, False, intrinsics={"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5,
                                                            "width": 64, "height": 48}))
    bus.publish(RunFinished(0, {}, False))
    return SimpleNamespace(n_frames=0)


def test_the_no_objects_warning_reaches_the_session_and_the_banner(env, seq, tmp_path):
    from app.viewer.history import EventInbox, RunHistory
    from app.viewer.live import LiveViewer

    _, choice = auto.choose_segmenter(open_seq(seq, 2))
    opener = OpenerWithChoice(choice)
    inbox = EventInbox()
    session = SlamSession(load_config("synthetic", FAST), opener, tmp_path / "out", inbox, run_fn=quick_run)
    opener.session = session
    viewer = LiveViewer(session, inbox, RunHistory(), port=0)
    try:
        session.start()
        session.join(10)
        assert opener.seen == ["segmenting frame 1 / 2", "segmenting frame 2 / 2"]   # the status line's text
        assert session.preparing is None and session.segmentation is choice
        viewer.flush()
        banner = viewer.panels.banner.content
        assert banner == segmentation_banner(choice)
        assert "⚠" in banner and f"`{choice.fix}`" in banner and "no usable segmentation model" in banner
        notes = []
        viewer.panels._greet(SimpleNamespace(add_notification=lambda title, body, **kw: notes.append((title, body))))
        assert notes and notes[0][0] == "No object masks" and choice.fix in notes[0][1]
    finally:
        session.stop(5)
        viewer.server.stop()         # the update thread was never started: flush() was called here
    # A choice with objects is a quiet line, no warning.
    quiet = segmentation_banner(auto.SegmentationChoice("cache", "masks of m.tflite from /x"))
    assert "⚠" not in quiet and "masks of m.tflite" in quiet
    assert segmentation_banner(None) == ""


def test_source_opener_prints_the_choice_once(env, seq, capsys):
    from app.commands.source_args import source_opener

    opener = source_opener(str(seq), True, None, None, None)
    cfg = load_config("synthetic", FAST + ["data.max_frames=2"])
    for _ in range(2):
        dataset, segmenter = opener(cfg)
        assert segmenter is None and opener.choice.kind == "none"
    err = capsys.readouterr().err
    assert err.count("warning: No object masks") == 1 and "gassidy segment --path" in err


# ----------------------------------------------------------------------------- the real slice


def _litert_missing() -> str | None:
    try:
        import ai_edge_litert  # noqa: F401
    except ImportError:
        return "the LiteRT runtime is not installed (pip install -e '.[litert]')"
    return None


@pytest.mark.skipif(not CROWD.is_dir(), reason=f"the BONN crowd slice is not at {CROWD} (../shared is absent)")
@pytest.mark.skipif(not MODEL.is_file(), reason=f"the shared YOLOv8n-seg model is not at {MODEL} (../shared is absent)")
@pytest.mark.skipif(_litert_missing() is not None, reason=_litert_missing() or "")
def test_crowd_with_the_shared_model_found_by_auto_gives_people(env, monkeypatch):
    """GASSIDY_MODELS=../shared/models and nothing else: the crowd slice (read-only) is
    segmented once into the user cache and read back with people in it."""
    monkeypatch.setenv("GASSIDY_MODELS", str(MODELS))
    cfg = load_config("bonn", ["data.start=90", "data.max_frames=4"])
    ds = dataset_from_config(CROWD, cfg, is_path=True)
    t0 = time.perf_counter()
    segmenter, choice = auto.choose_segmenter(ds, progress_bar=False)
    assert choice.kind == "cache" and MODEL.name in choice.detail, choice
    assert str(env / "cache" / "masks") in choice.detail
    assert time.perf_counter() - t0 < 30
    people = [i for f in ds for i in segmenter.segment(f) if i.class_name == "person"]
    assert people and all(i.mask.shape == (ds.intrinsics.height, ds.intrinsics.width) for i in people)
    assert json.loads((user_cache_dir(CROWD) / "instances.json").read_text())
    assert not os.access(CROWD / "masks", os.F_OK)          # the shared folder is left as it was
