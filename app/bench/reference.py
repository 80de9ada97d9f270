"""The paper's published numbers, shown beside our runs of the same real sequences.

Source: Wen et al., "Gassidy: Gaussian Splatting SLAM in Dynamic Environments"
(../shared/paper/gassidy.tex):

- Table I (label ``table: TUM-rgbd``) — ATE RMSE and Std (cm) on TUM RGB-D fr3;
- Table II (label ``table: BONN Dynamic RGB-D``) — the same on BONN RGB-D Dynamic;
- Table III (label ``table:bonn-results-vertical``) — PSNR (dB), SSIM and LPIPS (printed
  in %, stored here as fractions like our metrics) on BONN.

Rows "GassiDy (Ours)" and "GS-SLAM" (the static 3DGS SLAM our baseline imitates). The
published runs used whole sequences at full resolution; a bench run on the first frames
of a sequence or at a lower resolution is not the same experiment, and the report says so.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PublishedAte", "PublishedMap", "ATE", "MAP_QUALITY", "OTHERS_ATE_CM", "reference_for"]


@dataclass(frozen=True)
class PublishedAte:
    ate_rmse_cm: float
    ate_std_cm: float
    table: str


@dataclass(frozen=True)
class PublishedMap:
    psnr_db: float
    ssim: float       # fraction (the paper prints %)
    lpips: float      # fraction (the paper prints %)
    table: str


_T1, _T2, _T3 = "paper Table I (TUM RGB-D)", "paper Table II (BONN RGB-D Dynamic)", "paper Table III (BONN)"

# {method: {sequence: numbers}}
ATE: dict[str, dict[str, PublishedAte]] = {
    "gassidy": {
        "tum/walk_xyz": PublishedAte(3.5, 1.6, _T1),
        "tum/walk_half": PublishedAte(3.7, 1.9, _T1),
        "tum/walk_static": PublishedAte(0.6, 0.3, _T1),
        "tum/sit_half": PublishedAte(2.4, 1.4, _T1),
        "bonn/balloon": PublishedAte(2.6, 0.8, _T2),
        "bonn/balloon2": PublishedAte(7.6, 3.4, _T2),
        "bonn/ps_track": PublishedAte(10.3, 4.4, _T2),
        "bonn/ps_track2": PublishedAte(13.0, 4.8, _T2),
        "bonn/mv_box2": PublishedAte(5.4, 1.9, _T2),
    },
    "gs_slam": {
        "tum/walk_xyz": PublishedAte(37.2, 9.9, _T1),
        "tum/walk_half": PublishedAte(60.0, 20.7, _T1),
        "tum/walk_static": PublishedAte(8.4, 4.1, _T1),
        "tum/sit_half": PublishedAte(7.4, 5.4, _T1),
        "bonn/balloon": PublishedAte(39.5, 19.3, _T2),
        "bonn/balloon2": PublishedAte(35.6, 19.5, _T2),
        "bonn/ps_track": PublishedAte(93.3, 36.3, _T2),
        "bonn/ps_track2": PublishedAte(51.2, 19.1, _T2),
        "bonn/mv_box2": PublishedAte(6.1, 4.5, _T2),
    },
}

MAP_QUALITY: dict[str, dict[str, PublishedMap]] = {
    "gassidy": {
        "bonn/balloon": PublishedMap(24.0, 0.775, 0.325, _T3),
        "bonn/balloon2": PublishedMap(22.9, 0.715, 0.394, _T3),
        "bonn/ps_track": PublishedMap(24.6, 0.787, 0.328, _T3),
        "bonn/ps_track2": PublishedMap(24.2, 0.773, 0.320, _T3),
        "bonn/mv_box2": PublishedMap(25.5, 0.850, 0.251, _T3),
    },
    "gs_slam": {
        "bonn/balloon": PublishedMap(17.7, 0.714, 0.480, _T3),
        "bonn/balloon2": PublishedMap(19.4, 0.748, 0.366, _T3),
        "bonn/ps_track": PublishedMap(18.9, 0.731, 0.396, _T3),
        "bonn/ps_track2": PublishedMap(20.0, 0.756, 0.378, _T3),
        "bonn/mv_box2": PublishedMap(23.5, 0.836, 0.261, _T3),
    },
}

# Other systems' published whole-sequence ATE RMSE (cm) on the sequences the real slices
# in ../shared/data are cut from (its README lists them with the sources).
# References only: those runs used every frame of the sequence; ours use the slice.
OTHERS_ATE_CM: dict[str, dict[str, float]] = {
    "bonn/crowd": {"DynaSLAM": 1.6, "DDN-SLAM": 1.8, "YOLO-SLAM": 3.3, "ORB-SLAM2": 4.9, "ReFusion": 20.4,
                   "WildGS-SLAM (mono)": 1.5, "MonoGS (mono)": 11.3},
    # later frames of the same recording: the same whole-sequence figures
    "bonn/crowd_420": {"DynaSLAM": 1.6, "DDN-SLAM": 1.8, "YOLO-SLAM": 3.3, "ORB-SLAM2": 4.9, "ReFusion": 20.4,
                       "WildGS-SLAM (mono)": 1.5, "MonoGS (mono)": 11.3},
    "tum/fr1_rpy": {"ADD-SLAM": 1.7, "DVO-SLAM": 2.0, "ORB-SLAM3": 2.2, "MonoGS": 2.6, "SplaTAM": 3.2,
                    "NICE-SLAM": 3.4},
}

# Short-name aliases the registry also accepts for the same folders.
_ALIASES = {"bonn/person_tracking": "bonn/ps_track", "bonn/person_tracking2": "bonn/ps_track2",
            "bonn/moving_nonobstructing_box2": "bonn/mv_box2"}


def reference_for(sequence: str) -> dict:
    """{"ate": {method: {...}}, "map": {method: {...}}} for a sequence (empty dicts when the
    paper has no row for it, e.g. the synthetic scenes)."""
    key = _ALIASES.get(sequence, sequence)
    ate = {m: vars(t[key]) for m, t in ATE.items() if key in t}
    quality = {m: vars(t[key]) for m, t in MAP_QUALITY.items() if key in t}
    return {"ate": ate, "map": quality, "others_ate_cm": dict(OTHERS_ATE_CM.get(key, {}))}
