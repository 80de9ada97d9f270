"""The viewer in a real browser: headless Debian Chromium driven by Playwright (no browser
download). A tiny synthetic run (64x48, 10 frames) starts paused; the test steps it from
the page, checks that the θ control, the decisions table and the loss-flow plot exist,
sets θ through the page and finds it in decisions.jsonl, gets a refusal for an
out-of-range λ, and closes one of two tabs while the run goes on to its end. A second case
runs the viewer on a short window of the real BONN crowd slice (skipped without
../shared)."""
from __future__ import annotations

import importlib.util
import re
import time

import numpy as np
import pytest
from fast_settings import FAST

from app.viewer.headless import missing_reason

_MISSING = missing_reason()
pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(_MISSING is not None, reason=f"browser test skipped: {_MISSING}")]

N_FRAMES = 10
TIMEOUT_MS = 120_000


def wait_for(predicate, timeout_s: float = 120.0, what: str = "condition", viewer=None):
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}"
                         + (f"; {server_state(viewer)}" if viewer is not None else ""))


def server_state(viewer) -> str:
    """What the server side was doing: for the message of a failed wait on the page (a
    stalled run and a page that stopped updating look the same from the page)."""
    import sys
    import threading
    import traceback

    names = {t.ident: t.name for t in threading.enumerate()}
    stacks = "\n".join(f"--- thread {names.get(ident, ident)}\n" + "".join(traceback.format_stack(frame)[-6:])
                       for ident, frame in sys._current_frames().items())
    return (f"server: {viewer.history.n_processed} frames processed, running={viewer.session.running}, "
            f"paused={viewer.session.control.paused}, error={viewer.session.error!r}, "
            f"clients={len(viewer.server.get_clients())}, status={viewer.panels.status.content!r}\n{stacks}")


def page_shows(page, viewer, text, exact: bool = False, timeout_ms: int = TIMEOUT_MS) -> None:
    """Wait until the page shows ``text`` (Playwright's ``get_by_text``: a string or a
    pattern); on a timeout the error says what the server side was doing."""
    from playwright.sync_api import TimeoutError as PageTimeout

    locator = page.get_by_text(text, exact=exact)
    try:
        locator.first.wait_for(timeout=timeout_ms)
    except PageTimeout as exc:
        raise AssertionError(f"the page did not show {text!r} within {timeout_ms / 1000:.0f} s; "
                             f"{server_state(viewer)}") from exc


def input_next_to(page, label: str):
    """The number box of the viser input labelled ``label`` (a slider's companion box)."""
    uuid = page.locator("label", has_text=label).first.get_attribute("for")
    return page.locator(f'[id="{uuid}"]').locator("xpath=following-sibling::div//input").first \
        if page.locator(f'[id="{uuid}"]').evaluate("e => e.tagName") != "INPUT" else page.locator(f'[id="{uuid}"]')


def test_viewer_in_headless_chromium(tmp_path):
    from app.viewer.cli import build_parser, build_viewer
    from app.viewer.headless import chromium
    from gassidy_core.slam.outputs import read_decisions

    out = tmp_path / "run"
    argv = ["--frames", str(N_FRAMES), "--out", str(out), "--port", "0", "--paused"]
    for kv in FAST:
        argv += ["--set", kv]
    viewer = build_viewer(build_parser().parse_args(argv))
    viewer.start()
    url = f"http://127.0.0.1:{viewer.port}"
    try:
        with chromium() as browser:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            other = browser.new_page(viewport={"width": 800, "height": 600})
            page.goto(url)
            other.goto(url)
            wait_for(lambda: len(viewer.server.get_clients()) == 2, 60, "two connected clients", viewer)
            page_shows(page, viewer, "paused", exact=True)

            # Two frames through the page's Step button.
            step = page.get_by_role("button", name="Step one frame")
            step.click()
            page_shows(page, viewer, re.compile(r"frame 1 / 10"))
            step.click()
            page_shows(page, viewer, re.compile(r"frame 2 / 10"))

            # The θ control, the decisions table and the loss-flow plot are on the page.
            assert page.locator("label", has_text="θ (dynamic threshold)").count() == 1
            page_shows(page, viewer, "P(dyn)")
            assert page.locator("table").filter(has_text="person").count() >= 1
            assert page.locator(".uplot canvas").count() >= 1
            n_series = page.evaluate(
                "() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(p => p.chart.series.length)")
            assert n_series and max(n_series) >= 2, n_series   # x + background (+ objects)

            # θ through the page: applies from the next frame.
            theta_box = input_next_to(page, "θ (dynamic threshold)")
            theta_box.fill("0.95")
            theta_box.press("Enter")
            wait_for(lambda: viewer.session.current_config().dynamics.theta == 0.95, 30, "θ = 0.95 on the server", viewer)

            # An out-of-range value is refused, visibly, and not applied.
            lo_box = input_next_to(page, "λ_lo")
            lo_box.fill("0.99")
            lo_box.press("Enter")
            page_shows(page, viewer, re.compile("refused.*lambda_lo"))
            assert viewer.session.current_config().loss.lambda_lo == 0.88

            # Resume, then close the other tab while the remaining frames run. The wait is on
            # the server's own state, not on a passing "frame k / 10" on the page: a fast
            # machine can run past any one frame between two of Playwright's polls.
            page.get_by_role("button", name="Resume").click()
            wait_for(lambda: not viewer.session.control.paused, 30, "the run to resume", viewer)
            other.close()                                        # a tab closed mid-run
            page_shows(page, viewer, "finished", exact=True)
            page_shows(page, viewer, re.compile(r"frame 10 / 10"))
            assert not viewer.session.running and viewer.session.error is None
            time.sleep(1.0)  # let the last map upload and images reach the page
            page.screenshot(path=str(tmp_path / "viewer.png"))
    finally:
        viewer.close()

    assert (tmp_path / "viewer.png").stat().st_size > 10_000
    records = read_decisions(out / "decisions.jsonl").records
    assert [r["frame"] for r in records] == list(range(N_FRAMES))   # the run went to its end
    changed = [r for r in records if any(p.startswith("dynamics.theta=") for p in r["params_changed"])]
    assert len(changed) == 1 and changed[0]["params_changed"] == ["dynamics.theta=0.95"]
    k = changed[0]["frame"]
    assert k >= 2                                                 # frames 0 and 1 ran before the change
    assert all(r["theta"] == 0.999 for r in records[:k]) and all(r["theta"] == 0.95 for r in records[k:])
    assert all(r["params_changed"] == [] for r in records if r["frame"] != k)


from shared_material import SHARED_DATA
CROWD = SHARED_DATA / "rgbd_bonn_crowd"
REAL_FRAMES = 8


def _real_missing() -> str | None:
    if not CROWD.is_dir():
        return f"the BONN crowd slice is not at {CROWD} (../shared is absent)"
    if not list((SHARED_DATA.parent / "models").glob("*.tflite")):
        return f"no YOLO-seg model in {SHARED_DATA.parent / 'models'}"
    if importlib.util.find_spec("ai_edge_litert") is None:
        return "the LiteRT runtime is not installed (pip install -e '.[litert]')"
    return None


@pytest.mark.real_data
@pytest.mark.skipif(_real_missing() is not None, reason=f"real-data viewer test skipped: {_real_missing()}")
def test_viewer_on_the_real_crowd_slice(tmp_path, monkeypatch):
    """`GASSIDY_DATA=../shared/data gassidy-viewer --dataset bonn/crowd`, no step by hand:
    the default segmenter finds the shared model beside the data, segments the window
    ahead of SLAM into the (test-private) cache, and the page shows the people excluded,
    their loss flows, and no missing-masks banner."""
    from app.viewer.cli import build_parser, build_viewer
    from app.viewer.headless import chromium
    from app.viewer.live import excluded_now
    from gassidy_core.slam.outputs import read_decisions

    monkeypatch.setenv("GASSIDY_DATA", str(SHARED_DATA))
    out = tmp_path / "run"
    argv = ["--dataset", "bonn/crowd", "--set", "data.start=90", "--frames", str(REAL_FRAMES),
            "--set", "data.width=320", "--set", "data.height=240", "--out", str(out), "--port", "0"]
    viewer = build_viewer(build_parser().parse_args(argv))
    viewer.start()
    try:
        choice = viewer.session.segmentation
        assert choice is not None and choice.kind == "cache" and not choice.warning, choice
        with chromium() as browser:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(f"http://127.0.0.1:{viewer.port}")
            page_shows(page, viewer, "finished", exact=True)
            assert viewer.session.error is None
            people = page.locator("table tr").filter(has_text="person")
            try:                                              # the last frame's table reaches the page
                people.filter(has_text="excluded").first.wait_for(timeout=30_000)
            except Exception as exc:
                raise AssertionError(f"no person row says excluded: {people.all_inner_texts()}") from exc
            assert page.get_by_text("No object masks").count() == 0
            n_series = page.evaluate(
                "() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(p => p.chart.series.length)")
            assert n_series and max(n_series) >= 3, n_series  # x, background and the objects' flows
            page.screenshot(path=str(tmp_path / "viewer_crowd.png"))
            # The shown map leaves out the people excluded now, though the only snapshot
            # may come from a keyframe taken before they were judged dynamic.
            snap, last = viewer.history.snapshot, viewer.history.frame_at(viewer.history.n_processed - 1)
            out_now = {o.id for o in last.objects if o.excluded}
            assert out_now and out_now <= set(excluded_now(snap, last))
            assert viewer.scene.n_drawn == int((~np.isin(snap.object_ids, sorted(excluded_now(snap, last)))).sum())
    finally:
        viewer.close()
    records = read_decisions(out / "decisions.jsonl").records
    assert len(records) == REAL_FRAMES
    last = {o["id"]: o for o in records[-1]["objects"]}
    assert any(o["class"] == "person" and o["excluded"] for o in last.values()), last
    assert not any(o["excluded"] for o in last.values() if o["class"] != "person"), last
