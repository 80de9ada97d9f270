"""`gassidy export`: the static map as a mesh without the excluded people, the trajectory
as frusta, and clear errors for run folders that cannot be exported.

One short synthetic run (12 frames at 64x48, a keyframe at least every 3 frames, and a
fine phase long enough to stop on its loss: cut at 5 iterations, the run tracked 1.65 cm
off and even the export that keeps every object put no vertex inside the person, so the
check below had nothing to compare with) with the evidence filter, which keeps a new
object out until its frames show it static: the walking person is excluded in the first
frames, so the mesh must not contain them there.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

from app.cli import main
from tests.fast_settings import FAST_ARGS

FRAMES = 12
RUN_ARGS = ["--dataset", "synthetic/walking", "--frames", str(FRAMES), *FAST_ARGS,
            "--set", "keyframes.max_gap=3", "--set", "dynamics.filter=evidence",
            "--set", "tracking.fine_max_iters=20", "--quiet"]
#: How far inside the person's ground-truth body a vertex must lie to count. Not 0: the
#: map is built at the estimated poses (1-3 cm off the ground truth over these frames), the
#: floor touches the feet and a Gaussian's render spreads over its extent, so background
#: surface can lie within a centimetre or two of the body. Not 5 cm: the limbs are capsules
#: of 4-6 cm radius and the feet ellipsoids 4 cm high, so a 5 cm shrink would test only the
#: torso and head. At 2 cm a mesh that keeps the person has over 100 vertices inside at
#: every such frame (checked below), the export none.
MARGIN_M = 0.02


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("export_run") / "run"
    assert main(["run", *RUN_ARGS, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def exported(run_dir):
    out = run_dir.parent / "export"
    assert main(["export", str(run_dir), "--out", str(out), "--quiet"]) == 0
    return out


def _decisions(run_dir):
    return [json.loads(line) for line in (run_dir / "decisions.jsonl").read_text().splitlines() if line.strip()]


def _inside(prim, points: np.ndarray, margin: float) -> np.ndarray:
    """[N] bool: points inside ``prim`` (a synthetic capsule or ellipsoid) shrunk by ``margin``."""
    inv = np.linalg.inv(prim.pose)
    q = points @ inv[:3, :3].T + inv[:3, 3]
    if prim.kind == "capsule":
        length, radius = float(prim.size[0]), float(prim.size[1])
        axis = np.zeros_like(q)
        axis[:, 2] = np.clip(q[:, 2], 0.0, length)
        return np.linalg.norm(q - axis, axis=1) < radius - margin
    assert prim.kind == "ellipsoid", prim.kind
    semi = np.asarray(prim.size, np.float64) - margin   # inside the inner parallel body
    if (semi <= 0).any():
        return np.zeros(len(points), bool)
    return ((q / semi) ** 2).sum(1) < 1.0


def _person_hits(run_dir, vertices: np.ndarray) -> dict[int, int]:
    """{frame where the person was excluded: mesh vertices inside their ground-truth body}.
    The run's world is its first camera's: anchored to the ground truth by that frame."""
    from gassidy_core.config import load_config
    from gassidy_core.geometry import pose_c2w_from_tum
    from gassidy_core.slam.outputs import read_trajectory_lines
    from gassidy_core.slam.pipeline import dataset_from_config

    gen = dataset_from_config("synthetic/walking", load_config(run_dir / "config.yaml")).generator
    person = next(o for o in gen.objects if o.class_name == "person")
    first = read_trajectory_lines(run_dir / "trajectory.txt").records[0]
    to_gt = gen.cameras[0] @ np.linalg.inv(pose_c2w_from_tum(*first[1:]))
    points = vertices @ to_gt[:3, :3].T + to_gt[:3, 3]
    hits = {}
    for d in _decisions(run_dir):
        if any(o["id"] == person.id and o["excluded"] for o in d["objects"]):
            k = int(d["frame"])
            hits[k] = int(np.any([_inside(p, points, MARGIN_M) for p in person.prims_at(k)], axis=0).sum())
    return hits


def test_run_records_its_camera(run_dir):
    from gassidy_core.run_export import load_run
    from gassidy_core.slam.outputs import read_camera

    k = read_camera(run_dir / "camera.json")
    assert (k.width, k.height) == (64, 48)
    old = run_dir.parent / "no_camera"          # a run folder from before camera.json
    shutil.copytree(run_dir, old)
    (old / "camera.json").unlink()
    again = load_run(old)
    assert again.intrinsics == k and "dataset" in again.intrinsics_from


def test_mesh_has_the_room_but_not_the_excluded_person(run_dir, exported):
    from gassidy_core.run_export import export_run

    glb = trimesh.load(exported / "background.glb", force="mesh")
    ply = trimesh.load(exported / "background.ply")
    assert len(glb.faces) >= 1000 and len(ply.faces) == len(glb.faces)
    assert ply.visual.kind == "vertex"          # coloured by the render
    info = json.loads((exported / "export.json").read_text())
    assert info["faces"] == len(ply.faces) and 1 in info["excluded_ids"]

    hits = _person_hits(run_dir, np.asarray(ply.vertices))
    assert hits, "the walking person was never excluded: the run does not test the export"
    assert all(n == 0 for n in hits.values()), f"vertices inside the excluded person, by frame: {hits}"

    # The check has teeth: the same export keeping every object puts vertices inside them.
    _, kept, _ = export_run(run_dir, run_dir.parent / "export_all", drop_ids=[])
    kept_hits = _person_hits(run_dir, np.asarray(kept.vertices))
    assert sum(kept_hits.values()) > 10 * len(kept_hits), kept_hits


def test_trajectory_has_one_frustum_per_keyframe(run_dir, exported):
    from gassidy_core.geometry import pose_c2w_from_tum
    from gassidy_core.slam.outputs import read_trajectory_lines

    scene = trimesh.load(exported / "trajectory.glb")
    keyframes = [int(d["frame"]) for d in _decisions(run_dir) if d["keyframe"]]
    frusta = sorted(name for name in scene.geometry if name.startswith("keyframe_"))
    assert frusta == [f"keyframe_{k:06d}" for k in keyframes]
    assert "path" in scene.geometry
    poses = {f"{r[0]:.6f}": pose_c2w_from_tum(*r[1:]) for r in read_trajectory_lines(run_dir / "trajectory.txt").records}
    for d in _decisions(run_dir):                # each frustum's apex is its camera's centre
        if d["keyframe"]:
            centre = poses[f"{d['timestamp']:.6f}"][:3, 3]
            vertices = np.asarray(scene.geometry[f"keyframe_{d['frame']:06d}"].vertices)
            assert np.linalg.norm(vertices - centre, axis=1).min() < 0.02
    both = trimesh.load(exported / "scene.glb")
    assert "background" in both.geometry and len([n for n in both.geometry if n.startswith("keyframe_")]) == len(keyframes)


def _copy_run(run_dir, dest, *skip):
    shutil.copytree(run_dir, dest, ignore=lambda _d, names: [n for n in names if n in skip])
    return dest


def test_a_run_without_map_ply_is_a_clear_error(run_dir, tmp_path, capsys):
    bad = _copy_run(run_dir, tmp_path / "unfinished", "map.ply")
    assert main(["export", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert f"{bad / 'map.ply'} does not exist" in err and "has not finished" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_an_unreadable_map_ply_is_a_clear_error(run_dir, tmp_path, capsys):
    bad = _copy_run(run_dir, tmp_path / "broken", "map.ply")
    (bad / "map.ply").write_bytes(b"not a ply\n")
    assert main(["export", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert str(bad / "map.ply") in err and "not a readable PLY" in err and "Traceback" not in err


def test_a_run_without_keyframes_is_a_clear_error(run_dir, tmp_path, capsys):
    bad = _copy_run(run_dir, tmp_path / "no_keyframe", "decisions.jsonl")
    lines = [dict(d, keyframe=False) for d in _decisions(run_dir)]
    (bad / "decisions.jsonl").write_text("".join(json.dumps(d) + "\n" for d in lines))
    assert main(["export", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert str(bad / "decisions.jsonl") in err and "no frame of the run is a keyframe" in err
    assert main(["export", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 2
    assert "is not a folder" in capsys.readouterr().err
