"""The report's pictures (matplotlib, no display needed):

- :func:`trajectory_top_view` — estimated trajectories, each after the same SE(3) Umeyama
  alignment the ATE uses, against the ground truth, seen from above (world x-y: z is up
  in the synthetic room and in the TUM / BONN motion-capture frames);
- :func:`decision_timeline` — per object and frame: seen, judged dynamic this frame,
  excluded, and (where labels exist) actually moving; above it P(dynamic) against theta.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

__all__ = ["trajectory_top_view", "decision_timeline"]

_COLORS = {"gassidy": "tab:blue", "baseline": "tab:orange"}


def _save(fig, path: str | Path) -> Path:
    """Lay out, write and close ``fig``; returns the path."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    _pyplot().close(fig)
    return path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    return plt


def trajectory_top_view(path: str | Path, gt, estimates: Mapping[str, object], title: str) -> Path:
    """Write a PNG. ``gt``: gassidy_core.eval Trajectory or None; ``estimates``: {label:
    Trajectory} (camera-to-world). Ground truth is drawn over the estimates' time span only
    (a real sequence's groundtruth.txt covers more than a short run)."""
    from gassidy_core.errors import DatasetError
    from gassidy_core.eval.trajectory import compute_ate

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 4.6), dpi=110)
    spans = [(float(e.timestamps.min()), float(e.timestamps.max())) for e in estimates.values() if len(e)]
    if gt is not None and len(gt):
        keep = np.ones(len(gt), dtype=bool)
        if spans:
            t0, t1 = min(s[0] for s in spans) - 0.02, max(s[1] for s in spans) + 0.02
            keep = (gt.timestamps >= t0) & (gt.timestamps <= t1)
        p = gt.positions_m[keep] if keep.any() else gt.positions_m
        ax.plot(p[:, 0], p[:, 1], color="black", lw=2.2, label="ground truth", zorder=1)
        ax.plot(p[:1, 0], p[:1, 1], "o", color="black", ms=5, zorder=3)
    for label, est in estimates.items():
        if not len(est):
            continue
        aligned, note = est, " (not aligned)"
        if gt is not None:
            try:
                res = compute_ate(gt, est)
                aligned, note = res.aligned_est, f" (ATE {res.rmse_cm:.2f} cm)"
            except DatasetError:
                pass
        p = aligned.positions_m
        ax.plot(p[:, 0], p[:, 1], color=_COLORS.get(label, None), lw=1.4, label=label + note, zorder=2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def decision_timeline(path: str | Path, decisions: Sequence[dict], title: str,
                      moving: Mapping[int, set[int]] | None = None) -> Path | None:
    """Write a PNG of the decisions.jsonl ``decisions`` (one dict per frame); ``moving``:
    {frame: ids that moved in that frame} from the ground truth, or None. Returns None
    (and writes nothing) when no frame has an object."""
    ids = sorted({int(o["id"]) for d in decisions for o in d.get("objects", ())})
    if not ids:
        return None
    plt = _pyplot()
    classes = {int(o["id"]): o["class"] for d in decisions for o in d.get("objects", ())}
    frames = [int(d["frame"]) for d in decisions]
    n = max(frames) + 1 if frames else 1
    fig, (ax_p, ax_t) = plt.subplots(2, 1, figsize=(max(6.0, min(14.0, n * 0.12 + 3)), 1.6 + 0.55 * len(ids) + 1.8),
                                     dpi=110, sharex=True, gridspec_kw={"height_ratios": [1.2, 0.35 + 0.3 * len(ids)]})
    cmap = plt.get_cmap("tab10")
    for k, oid in enumerate(ids):
        xs, ps = [], []
        for d in decisions:
            for o in d.get("objects", ()):
                if int(o["id"]) == oid and o.get("p_dynamic") is not None:
                    xs.append(int(d["frame"]))
                    ps.append(float(o["p_dynamic"]))
        ax_p.plot(xs, ps, ".-", color=cmap(k % 10), lw=1, ms=3, label=f"{oid} {classes[oid]}")
    thetas = [float(d["theta"]) for d in decisions if d.get("theta") is not None]
    if thetas:
        ax_p.step(frames, thetas, where="mid", color="red", ls="--", lw=1, label="theta")
    ax_p.set_ylabel("P(dynamic)")
    ax_p.set_ylim(-0.05, 1.05)
    ax_p.grid(alpha=0.3)
    ax_p.legend(fontsize=7, ncol=min(4, len(ids) + 1), loc="lower left")
    ax_p.set_title(title, fontsize=9)

    # one band per object: grey seen, red excluded, a dark tick when judged dynamic this
    # frame, and a blue strip under the band where the ground truth says it moved
    for row, oid in enumerate(ids):
        y = len(ids) - 1 - row
        for d in decisions:
            f = int(d["frame"])
            obj = next((o for o in d.get("objects", ()) if int(o["id"]) == oid), None)
            if obj is not None:
                color = "tab:red" if obj.get("excluded") else "0.8"
                ax_t.add_patch(plt.Rectangle((f - 0.5, y - 0.05), 1.0, 0.45, color=color, lw=0))
                if obj.get("dynamic_now"):
                    ax_t.plot([f], [y + 0.18], marker="|", color="black", ms=8)
            if moving is not None and oid in moving.get(f, ()):
                ax_t.add_patch(plt.Rectangle((f - 0.5, y - 0.32), 1.0, 0.18, color="tab:blue", lw=0))
    ax_t.set_yticks(range(len(ids)))
    ax_t.set_yticklabels([f"{oid} {classes[oid]}" for oid in reversed(ids)], fontsize=8)
    ax_t.set_ylim(-0.6, len(ids) - 0.4)
    ax_t.set_xlim(-0.5, n - 0.5)
    ax_t.set_xlabel("frame")
    handles = [plt.Rectangle((0, 0), 1, 1, color="0.8"), plt.Rectangle((0, 0), 1, 1, color="tab:red"),
               plt.Line2D([], [], marker="|", color="black", ls="", ms=8)]
    labels = ["used (static)", "excluded", "dynamic this frame"]
    if moving is not None:
        handles.append(plt.Rectangle((0, 0), 1, 1, color="tab:blue"))
        labels.append("moving (ground truth)")
    ax_t.legend(handles, labels, fontsize=7, ncol=len(labels), loc="upper center", bbox_to_anchor=(0.5, -0.35))
    return _save(fig, path)
