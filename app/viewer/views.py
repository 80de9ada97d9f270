"""What each panel shows, computed from a :class:`~app.viewer.history.FrameRecord` as
plain data (images, markdown, plot arrays); :mod:`app.viewer.panels` only hands these to
viser. Kept free of viser so the tests check the content without a browser."""
from __future__ import annotations

import math

import numpy as np

from app.viewer.history import FrameRecord, ObjectRecord, RunHistory

__all__ = ["decision_rgb", "mask_overlay", "decisions_markdown", "status_markdown", "loss_flow_plot",
           "MASK_LEGEND", "object_stroke"]

_EXCLUDED = (220, 40, 40)     # left out of tracking and mapping
_DYNAMIC = (245, 150, 20)     # judged dynamic this frame, not (yet / any more) excluded
_STATIC = (40, 185, 80)       # static and in use
_UNKNOWN = (120, 140, 210)    # no decision (no loss flow yet)

MASK_LEGEND = ("<span style='color:#dc2828'>■</span> excluded · "
               "<span style='color:#f59614'>■</span> dynamic now · "
               "<span style='color:#28b950'>■</span> static · "
               "<span style='color:#788cd2'>■</span> undecided")

# Distinct line colours for the loss-flow plot (the background is grey).
_PALETTE = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#9a6324",
            "#469990", "#808000")


def decision_rgb(obj: ObjectRecord) -> tuple[int, int, int]:
    """The overlay colour of an object: its lifecycle state first, then this frame's decision."""
    if obj.evidence_state == "undecided":   # out of tracking until its frames show it static
        return _UNKNOWN
    if obj.excluded:
        return _EXCLUDED
    if obj.dynamic_now:
        return _DYNAMIC
    return _UNKNOWN if obj.decision == "unknown" else _STATIC


def object_stroke(object_id: int) -> str:
    return _PALETTE[int(object_id) % len(_PALETTE)]


def mask_overlay(rgb: np.ndarray | None, mask_ids: np.ndarray, objects: list[ObjectRecord],
                 alpha: float = 0.5) -> np.ndarray:
    """uint8 [h, w, 3]: ``rgb`` (grey when None: the frame's picture is no longer kept)
    with every object's pixels blended towards its decision colour. ``mask_ids`` [h, w]
    holds ids mod 256 (as the core sends them)."""
    ids = np.asarray(mask_ids)
    h, w = ids.shape
    base = np.full((h, w, 3), 96, np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
    if base.shape[:2] != (h, w):
        import cv2

        base = cv2.resize(base, (w, h), interpolation=cv2.INTER_AREA)
    out = base.astype(np.float32)
    colour = np.zeros((256, 3), np.float32)
    used = np.zeros(256, bool)
    for obj in objects:
        colour[obj.id % 256] = decision_rgb(obj)
        used[obj.id % 256] = True
    used[0] = False  # background
    sel = used[ids]
    out[sel] = (1 - alpha) * out[sel] + alpha * colour[ids[sel]]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _p(value: float) -> str:
    return "—" if not math.isfinite(value) else f"{value:.4f}"


def _share(value: float) -> str:
    return "—" if not math.isfinite(value) else f"{100 * value:.0f} %"


def _vote(value: float) -> str:
    return "—" if not math.isfinite(value) else f"{value:+.2f}"


def decisions_markdown(rec: FrameRecord | None) -> str:
    """The decisions table of one frame (id, class, P(dynamic), its pixels in front of the
    map and in the free space of the frame ``free_space_gap`` back, decision, votes, lifecycle
    state, frames until return)."""
    if rec is None:
        return "_no frame processed yet_"
    head = (f"**frame {rec.frame}** · θ = {rec.theta:g} · λ = {rec.lambda_a:.3f}"
            + (" · keyframe" if rec.keyframe else ""))
    if not rec.objects:
        return head + "\n\n_no objects in this frame_"
    rows = ["| id | class | P(dyn) | in front of map | in free space | decision | votes: depth / flows "
            "| P(moving) so far | state | back in |", "|---:|---|---:|---:|---:|---|---|---:|---|---:|"]
    for o in rec.objects:
        back = str(o.frames_until_return) if o.excluded else "—"
        rows.append(f"| {o.id} | {o.class_name} | {_p(o.p_dynamic)} | {_share(o.depth_conflict)} | "
                    f"{_share(o.free_space)} | {o.decision} | "
                    f"{_vote(o.llr_depth)} / {_vote(o.llr_flows)} | {_p(o.p_moving)} | {o.state} | {back} |")
    changed = f"\n\nchanged from this frame: `{'`, `'.join(rec.params_changed)}`" if rec.params_changed else ""
    return head + "\n\n" + "\n".join(rows) + changed


def status_markdown(history: RunHistory, *, shown: FrameRecord | None, state: str, error: str | None = None,
                    overhead_note: str = "") -> str:
    """The status line: frame i / N, tracking fps, mapping keyframes/s, #Gaussians,
    #keyframes, ATE so far, frames lost / recovered (when any), run state."""
    n, total = history.n_processed, history.info.n_frames
    last = history.frame_at(n - 1) if n else None
    parts = [f"**{state}**", f"frame {n} / {total}" if total else f"frame {n}"]
    fps = history.fps()
    if fps is not None:
        parts.append(f"tracking {fps:.2f} fps")
    mapping = history.mapping_rate()
    if mapping is not None:
        parts.append(f"mapping {mapping[0]:.2f} keyframes/s ({mapping[1] / 1000:.1f} s each)")
    if last is not None:
        parts.append(f"{last.n_gaussians:,} Gaussians")
        parts.append(f"{last.n_keyframes} keyframes")
        if last.ate_cm_so_far is not None and math.isfinite(last.ate_cm_so_far):
            parts.append(f"ATE {last.ate_cm_so_far:.2f} cm")
    if history.frames_lost:
        parts.append(f"tracking lost on {history.frames_lost} frame(s), recovered {history.frames_recovered} time(s)")
    text = " · ".join(parts)
    if shown is not None and last is not None and shown.position != last.position:
        text += f"  \nshowing frame {shown.frame} (history)"
    if history.finished is not None and history.finished.error:
        error = error or history.finished.error
    if error:
        text += f"  \n⚠ {error}"
    return text + (f"  \n{overhead_note}" if overhead_note else "")


def loss_flow_plot(rec: FrameRecord | None) -> tuple[tuple[np.ndarray, ...], tuple[dict, ...]]:
    """uPlot data and series: x = coarse iteration k (flow dL_k = L_{k+1} - L_k), one line
    for the background and one per object with a flow, labelled with its GMM posterior."""
    if rec is None or rec.background_loss_flow.size == 0:
        x = np.arange(1, 3, dtype=np.float64)
        return (x, np.zeros(2)), ({"label": "iteration"}, {"label": "background", "stroke": "#888888", "width": 2})
    k = rec.background_loss_flow.size
    x = np.arange(1, k + 1, dtype=np.float64)
    data = [x, rec.background_loss_flow.astype(np.float64)]
    series: list[dict] = [{"label": "iteration"}, {"label": "background", "stroke": "#888888", "width": 2}]
    for o in rec.objects:
        flow = o.loss_flow.astype(np.float64)
        if flow.size != k or not np.isfinite(flow).all():
            continue  # no coarse flow for this object this frame (e.g. it just appeared)
        data.append(flow)
        series.append({"label": f"#{o.id} {o.class_name} P={_p(o.p_dynamic)} {o.decision}",
                       "stroke": object_stroke(o.id), "width": 2, "dash": [6, 3] if o.excluded else []})
    return tuple(data), tuple(series)
