"""The GUI panel: status line, images, loss-flow plot, decisions table, controls, export.

Handles are created once; :meth:`Panels.show_frame` and :meth:`Panels.set_status` assign
new content (the update thread calls them, at most ~10 Hz). GUI callbacks run in viser's
thread pool: they validate and forward requests to the session and never wait for the
SLAM thread. A server-side assignment of a value also fires the callbacks, with
``event.client`` None; those are ignored so a revert never loops.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from app.viewer.history import FrameRecord, decode_image
from app.viewer.scene import EXCLUDED_MODES
from app.viewer.views import MASK_LEGEND, decisions_markdown, loss_flow_plot, mask_overlay
from gassidy_core.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from app.viewer.session import SlamSession

__all__ = ["Panels", "PanelHost", "THETA_LABEL", "segmentation_banner"]

log = logging.getLogger("gassidy.viewer")

THETA_LABEL = "θ (dynamic threshold)"
_BLANK = np.full((60, 80, 3), 40, np.uint8)


def segmentation_banner(choice: Any) -> str:
    """The banner at the top of the panel from the session's SegmentationChoice: a warning
    with the fix command when a run has no objects though nobody declined them, else a
    muted line saying where the objects come from ("" when nothing is known)."""
    if choice is None:
        return ""
    if choice.warning:
        lines = [f"<span style='color:#e65a1e'>⚠ **objects: {choice.detail}**</span>"]
        if choice.fix:
            lines.append(f"Fix: `{choice.fix}`")
        lines.append(f"<span style='font-size:0.85em'>{choice.warning}</span>")
        return "  \n".join(lines)
    return f"<span style='color:#888888'>objects: {choice.detail}</span>"


def _side_by_side(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray:
    """[h, wa + 4 + wb, 3]: two thumbnails with a thin dark gap (rendered RGB | depth)."""
    imgs = [x if x is None or x.ndim == 3 else np.repeat(x[..., None], 3, 2) for x in (a, b)]
    imgs = [x for x in imgs if x is not None]
    if not imgs:
        return _BLANK
    h = max(x.shape[0] for x in imgs)
    padded = [np.pad(x, ((0, h - x.shape[0]), (0, 0), (0, 0))) for x in imgs]
    gap = np.zeros((h, 4, 3), np.uint8)
    out = padded[0] if len(padded) == 1 else np.concatenate([padded[0], gap, padded[1]], 1)
    return np.ascontiguousarray(out)


class PanelHost(Protocol):
    """What the panels ask of the viewer that owns them (:class:`app.viewer.live.LiveViewer`
    is one): the session to read and send requests to, and the display requests of the GUI
    callbacks. The panels take this rather than the viewer class, so the viewer imports the
    panels and never the other way round."""

    session: SlamSession

    def restart(self) -> None: ...

    def wake(self) -> None: ...

    def show_position(self, position: int) -> int: ...

    def set_follow(self, follow: bool) -> None: ...

    def set_excluded_mode(self, mode: str) -> None: ...

    def set_show_gt(self, visible: bool) -> None: ...

    def export(self, what: str) -> Path: ...


class Panels:
    def __init__(self, server, app: PanelHost) -> None:
        self.server, self.app = server, app
        gui = server.gui
        cfg = app.session.current_config()
        self._status_text = ""
        self._banner_text = ""
        self._warned = ""                       # the warning the clients were last notified of
        self.banner = gui.add_markdown("")      # where the objects come from; a warning when nowhere
        self.status = gui.add_markdown("starting…")
        self.message = gui.add_markdown("")

        with gui.add_folder("Frame"):
            self.frame_slider = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0, disabled=True,
                                               hint="go back to any processed frame")
            self.follow = gui.add_checkbox("follow live", True, hint="show each new frame as it is processed")
            self.rgb_image = gui.add_image(_BLANK, label="observed RGB, objects by decision", format="jpeg",
                                           jpeg_quality=85)
            gui.add_markdown(MASK_LEGEND)
            self.render_image = gui.add_image(_BLANK, label="rendered RGB | rendered depth", format="jpeg",
                                              jpeg_quality=85)
        with gui.add_folder("Decisions"):
            self.table = gui.add_markdown(decisions_markdown(None))
        with gui.add_folder("Loss flows"):
            data, series = loss_flow_plot(None)
            self._plot_x: tuple[float, float] = (float(data[0][0]), float(data[0][-1]))
            self.plot = gui.add_uplot(data, series, title="loss flow ΔL_k = L_k+1 − L_k (coarse iterations)",
                                      aspect=2.0, legend={"show": True, "live": False},
                                      scales=self._plot_scales(), axes=({"label": "iteration k"}, {}))
        with gui.add_folder("Controls"):
            theta = float(cfg.dynamics.theta)
            self.theta = gui.add_slider(THETA_LABEL, min=min(0.5, theta), max=max(0.9999, theta), step=0.0001,
                                        initial_value=theta,
                                        hint="an object is dynamic in a frame when P(dynamic) > θ")
            self.lambda_lo = gui.add_number("λ_lo", float(cfg.loss.lambda_lo), min=0.0, max=1.0, step=0.01,
                                            hint="photometric weight when every depth pixel is valid")
            self.lambda_up = gui.add_number("λ_up", float(cfg.loss.lambda_up), min=0.0, max=1.0, step=0.01,
                                            hint="photometric weight when no depth pixel is valid")
            self.stride = gui.add_number("frame stride", int(cfg.data.stride), min=1, step=1,
                                         hint="use every k-th frame from the next frame on")
            self.pause = gui.add_button("Pause", icon=None)
            self.resume = gui.add_button("Resume")
            self.step = gui.add_button("Step one frame")
            self.restart = gui.add_button("Restart from frame 0", color="orange",
                                          hint="start over with the parameters in force now")
        with gui.add_folder("Scene", expand_by_default=False):
            self.excluded_mode = gui.add_dropdown("excluded objects", EXCLUDED_MODES, initial_value="hide",
                                                  hint="Gaussians of currently excluded objects")
            self.show_gt = gui.add_checkbox("ground truth", True, hint="the aligned ground-truth trajectory (blue)")
            gui.add_markdown("<span style='color:#e65a1e'>■</span> estimate · "
                             "<span style='color:#2878e6'>■</span> ground truth · "
                             "<span style='color:#78788c'>■</span> keyframes")
        with gui.add_folder("Export", expand_by_default=False):
            self.export_buttons = {what: gui.add_button(label) for what, label in
                                   (("map", "Export map PLY"), ("trajectory", "Export trajectory"),
                                    ("decisions", "Export decision log"),
                                    ("mesh", "Export mesh (GLB, PLY)"))}
            self.export_message = gui.add_markdown(f"writes into `{app.session.out_dir / 'export'}`")
        self._wire()
        server.on_client_connect(self._greet)

    # ------------------------------------------------------------------ callbacks

    def _wire(self) -> None:
        self.theta.on_update(lambda ev: self._live_change(ev, "dynamics.theta", self.theta))
        self.lambda_lo.on_update(lambda ev: self._live_change(ev, "loss.lambda_lo", self.lambda_lo))
        self.lambda_up.on_update(lambda ev: self._live_change(ev, "loss.lambda_up", self.lambda_up))
        self.stride.on_update(lambda ev: self._live_change(ev, "data.stride", self.stride))
        self.pause.on_click(lambda ev: self._control(ev, "pause"))
        self.resume.on_click(lambda ev: self._control(ev, "resume"))
        self.step.on_click(lambda ev: self._control(ev, "step"))
        self.restart.on_click(lambda ev: self._control(ev, "restart"))
        self.frame_slider.on_update(self._scrub)
        self.follow.on_update(self._follow)
        self.excluded_mode.on_update(self._excluded)
        self.show_gt.on_update(self._gt)
        for what, button in self.export_buttons.items():
            button.on_click(lambda ev, what=what: self._export(ev, what))

    def _config_value(self, key: str) -> Any:
        section, name = key.split(".", 1)
        return getattr(getattr(self.app.session.current_config(), section), name)

    def _live_change(self, event, key: str, handle) -> None:
        if event.client is None:
            return  # our own assignment (a revert or a restart's reset)
        value = handle.value
        text = f"{key}={int(value) if key == 'data.stride' else float(value)!r}"
        try:
            self.app.session.set_overrides([text])
        except ConfigError as exc:
            self.refuse(event.client, f"refused `{text}`: {exc}")
            handle.value = self._config_value(key)  # show what is actually in force
            return
        when = "from the next frame" if self.app.session.running else "at the next restart"
        self.inform(f"`{text}` applies {when} (recorded in decisions.jsonl `params_changed`)")

    def _control(self, event, action: str) -> None:
        s = self.app.session
        if action == "pause":
            s.pause()
            self.inform("paused after the current frame")
        elif action == "resume":
            s.resume()
            self.inform("running")
        elif action == "step":
            s.step(1)
            self.inform("one more frame, then paused")
        elif action == "restart":
            self.inform("restarting: waiting for the current frame to finish…")
            try:
                self.app.restart()
            except Exception as exc:  # noqa: BLE001 - e.g. the input folder vanished: say so, keep running
                self.refuse(event.client, f"restart failed: {exc}")
                return
            self.inform("restarted from frame 0 with the current parameters")
        self.app.wake()

    def _scrub(self, event) -> None:
        if event.client is None:
            return
        self.follow.value = False
        shown = self.app.show_position(int(self.frame_slider.value))
        if shown != int(self.frame_slider.value):       # out of range: the box says what is shown
            self.frame_slider.value = shown

    def _follow(self, event) -> None:
        if event.client is None:
            return
        self.app.set_follow(bool(self.follow.value))

    def _excluded(self, event) -> None:
        self.app.set_excluded_mode(str(self.excluded_mode.value))

    def _gt(self, event) -> None:
        self.app.set_show_gt(bool(self.show_gt.value))

    def _export(self, event, what: str) -> None:
        try:
            path = self.app.export(what)
        except Exception as exc:  # noqa: BLE001 - ExportError or a disk error: shown, never raised
            self.export_message.content = f"⚠ export {what}: {exc}"
            if event.client is not None:
                event.client.add_notification("Export failed", str(exc), color="red", auto_close_seconds=8)
            return
        self.export_message.content = f"wrote `{path}`"
        if event.client is not None:
            event.client.add_notification("Exported", f"wrote {path}", color="green", auto_close_seconds=6)

    # ------------------------------------------------------------------ messages

    def refuse(self, client, text: str) -> None:
        """A refused request: a warning under the status line and a notification to the
        client that sent it."""
        log.warning("viewer: %s", text)
        self.message.content = f"⚠ **{text}**"
        if client is not None:
            client.add_notification("Not applied", text, color="red", auto_close_seconds=10)

    def inform(self, text: str) -> None:
        self.message.content = text

    def set_banner(self, choice: Any) -> None:
        """Show the session's segmentation choice; a new warning is also a notification to
        every connected client (one connecting later gets it from :meth:`_greet`)."""
        text = segmentation_banner(choice)
        if text != self._banner_text:
            self._banner_text = text
            self.banner.content = text
        warning = getattr(choice, "warning", "") or ""
        if warning and warning != self._warned:
            self._warned = warning
            for client in self.server.get_clients().values():
                self._notify(client, choice)

    def _greet(self, client) -> None:
        choice = self.app.session.segmentation
        if getattr(choice, "warning", ""):
            self._notify(client, choice)

    @staticmethod
    def _notify(client, choice) -> None:
        body = f"objects: {choice.detail}. Fix: {choice.fix}" if choice.fix else f"objects: {choice.detail}"
        client.add_notification("No object masks", body, color="yellow", with_close_button=True)

    # ------------------------------------------------------------------ content

    def _plot_scales(self) -> dict:
        # Iterations, not time (uPlot's default x); a fixed range because the client keeps
        # the first x range across data updates otherwise.
        return {"x": {"time": False, "range": self._plot_x}}

    def set_status(self, text: str) -> None:
        if text != self._status_text:
            self._status_text = text
            self.status.content = text

    def set_n_frames(self, n: int, follow_position: int | None) -> None:
        """The slider's range after n processed frames; moves it when following live."""
        if n >= 2:
            self.frame_slider.max = n - 1
            self.frame_slider.disabled = False
        if follow_position is not None:
            self.frame_slider.value = follow_position

    def reset_controls(self) -> None:
        """A new run: the controls show the config in force."""
        cfg = self.app.session.current_config()
        self.theta.value = float(cfg.dynamics.theta)
        self.lambda_lo.value = float(cfg.loss.lambda_lo)
        self.lambda_up.value = float(cfg.loss.lambda_up)
        self.stride.value = int(cfg.data.stride)
        self.frame_slider.value = 0
        self.frame_slider.max = 1
        self.frame_slider.disabled = True
        self.follow.value = True

    def show_frame(self, rec: FrameRecord | None) -> None:
        """Images, loss-flow plot and decisions table of one frame."""
        if rec is None:
            return
        rgb = decode_image(rec.rgb_jpeg) if rec.rgb_jpeg else None
        if rec.mask_png:
            self.rgb_image.image = mask_overlay(rgb, decode_image(rec.mask_png), rec.objects)
        elif rgb is not None:
            self.rgb_image.image = rgb
        rendered = decode_image(rec.rendered_jpeg) if rec.rendered_jpeg else None
        depth = decode_image(rec.depth_jpeg) if rec.depth_jpeg else None
        if rendered is not None or depth is not None:
            self.render_image.image = _side_by_side(rendered, depth)
        data, series = loss_flow_plot(rec)
        # One atomic batch: the client must never see series and data of different lengths.
        x_range = (float(data[0][0]), float(data[0][-1]))
        with self.server.atomic():
            if x_range != self._plot_x:  # the coarse iteration count changed (a live change)
                self._plot_x = x_range
                self.plot.scales = self._plot_scales()
            self.plot.series = series
            self.plot.data = data
        self.table.content = decisions_markdown(rec)

