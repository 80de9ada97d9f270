"""End to end on synthetic sequences with exact poses and moving-object labels.

Settings as in `gassidy bench --quick` and the viewer's built-in scene: 60 frames at 160x120,
tracking at full processing size, a keyframe at least every 5 frames. One to two minutes per
run on two cores; each sequence runs once per module.
"""
from __future__ import annotations

import numpy as np
import pytest

from gassidy_core.config import load_config
from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.eval.trajectory import Trajectory, compute_ate
from gassidy_core.slam.system import SlamSystem

pytestmark = pytest.mark.slow

SETTINGS = ["keyframes.max_gap=5", "tracking.resolution_scale=1.0"]
# Every core: tracking and mapping give the same result on any thread count (tested in
# test_map_worker.py); on one thread this pair of runs took 1.5x as long.
LITERAL_SEEDING = ["mapping.seed_explained=true", "mapping.threaded=false"]


def run(variant: str, baseline: bool = False, frames: int = 60, sets: list[str] = ()):
    seq = generate_sequence(variant, n_frames=frames, width=160, height=120, seed=0)
    cfg = load_config("synthetic", SETTINGS + list(sets) + (["slam.dynamic=false"] if baseline else []))
    system = SlamSystem(cfg, seq.frames[0].intrinsics)
    excluded = []
    for f in seq.frames:
        ev = system.process(f, f.extras["instances"])
        excluded.append({o.id for o in ev.objects if o.excluded})
    gt = Trajectory(np.array([f.timestamp for f in seq.frames]), np.stack([f.gt_pose_c2w for f in seq.frames]))
    ate = compute_ate(gt, Trajectory(np.array(system.timestamps), np.stack(system.poses_c2w)))
    moving = [set(seq.labels[f.stem]["moving"]) for f in seq.frames]
    return ate.rmse_cm, excluded, moving, seq.instances_classes


@pytest.fixture(scope="module")
def walking():
    return run("walking")


@pytest.fixture(scope="module")
def moved_box():
    return run("moved_box")


def _id_of(classes: dict[int, str], name: str) -> int:
    return next(i for i, c in classes.items() if c == name)


@pytest.fixture(scope="module")
def walking_literal_seeding():
    return run("walking", sets=LITERAL_SEEDING)


@pytest.fixture(scope="module")
def walking_baseline_literal_seeding():
    return run("walking", baseline=True, sets=LITERAL_SEEDING)


def test_walking_beats_the_static_baseline(walking_literal_seeding, walking_baseline_literal_seeding):
    """One distant walker covers 7 % of the view, so the baseline is hurt only a little.
    With the paper's seeding (every keyframe seeds all usable pixels, docs/design.md §5) and
    sequential mapping: Gassidy 1.04 cm, baseline 1.49 cm (the same on one thread and on
    two; 1.40 vs 1.49 before the warm-started fine phase, 1.35 vs 1.51 before the fused
    tracking loss and the joint probation fit). With the default seeding (only where the
    map lacks the surface, chosen on the real crowd slice) 1.49 vs 1.73 cm (the two were
    level, 1.90 vs 1.75, before the warm-started fine phase).
    The hard synthetic scene and the real crowd slice carry the claim."""
    ate, base = walking_literal_seeding[0], walking_baseline_literal_seeding[0]
    assert ate < 0.95 * base, f"Gassidy {ate:.2f} cm vs baseline {base:.2f} cm"


def test_walker_is_excluded_while_it_moves_and_the_chair_never(walking):
    _, excluded, moving, classes = walking
    person, chair = _id_of(classes, "person"), _id_of(classes, "chair")
    moving_frames = [k for k, m in enumerate(moving) if person in m and k > 0]  # frame 0 has no decision
    assert len(moving_frames) >= 10
    hit = sum(person in excluded[k] for k in moving_frames) / len(moving_frames)
    assert hit >= 0.7, f"walker excluded in {hit:.0%} of the frames where it moves"
    assert not any(chair in e for e in excluded), "the static chair was excluded"


def test_moved_box_is_excluded_while_moving_and_comes_back(moved_box):
    _, excluded, moving, classes = moved_box
    box, chair = _id_of(classes, "box"), _id_of(classes, "chair")
    moving_frames = [k for k, m in enumerate(moving) if box in m]
    first, last = moving_frames[0], moving_frames[-1]
    assert len(moving_frames) >= 10 and last < len(moving) - 15
    before = [box in excluded[k] for k in range(1, first)]
    during = [box in excluded[k] for k in moving_frames]
    after = [box in excluded[k] for k in range(last + 10, len(moving))]  # time to return
    assert sum(before) == 0, "the box was excluded before it moved"
    assert sum(during) / len(during) >= 0.7, f"excluded in {sum(during)}/{len(during)} moving frames"
    assert sum(after) / len(after) <= 0.3, f"still excluded in {sum(after)}/{len(after)} frames after it stopped"
    assert not any(chair in e for e in excluded)
