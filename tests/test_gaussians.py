"""GaussianMap bookkeeping and the 3DGS PLY layout."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from gassidy_core.gaussians import GaussianMap
from gassidy_core.ply import PLY_PROPERTIES, SH_C0, load_ply, save_ply


def random_map(n: int = 50, seed: int = 0, dtype: torch.dtype = torch.float32) -> GaussianMap:
    gen = torch.Generator().manual_seed(seed)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=-1)
    return GaussianMap(
        means=torch.randn(n, 3, generator=gen).to(dtype),
        log_scales=(torch.randn(n, 3, generator=gen) - 3).to(dtype),
        quats=quats.to(dtype),
        colors=torch.rand(n, 3, generator=gen).to(dtype),
        opacity_logits=torch.randn(n, generator=gen).to(dtype),
        object_ids=torch.randint(0, 5, (n,), generator=gen),
        keyframe_ids=torch.randint(0, 1000, (n,), generator=gen),
    )


def assert_maps_equal(a: GaussianMap, b: GaussianMap, atol: float = 1e-6) -> None:
    assert len(a) == len(b)
    for name in ("means", "log_scales", "quats", "colors", "opacity_logits"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=atol, rtol=1e-6, msg=name)
    assert torch.equal(a.object_ids, b.object_ids)
    assert torch.equal(a.keyframe_ids, b.keyframe_ids)


# ------------------------------------------------------------------ GaussianMap


def test_empty_and_len() -> None:
    m = GaussianMap.empty()
    m.validate()
    assert len(m) == 0 and m.dtype == torch.float32 and m.device.type == "cpu"
    m64 = GaussianMap.empty(dtype=torch.float64)
    assert m64.means.dtype == torch.float64 and m64.object_ids.dtype == torch.int64


def test_from_points() -> None:
    pts = torch.randn(10, 3)
    cols = torch.rand(10, 3)
    m = GaussianMap.from_points(pts, cols, torch.full((10,), 0.02), object_ids=torch.arange(10), keyframe_id=7, opacity=0.5)
    assert len(m) == 10
    torch.testing.assert_close(m.scales, torch.full((10, 3), 0.02))
    torch.testing.assert_close(m.opacities, torch.full((10,), 0.5))
    torch.testing.assert_close(m.quats, torch.tensor([[1.0, 0, 0, 0]]).expand(10, 4))
    assert torch.equal(m.keyframe_ids, torch.full((10,), 7))
    assert torch.equal(m.object_ids, torch.arange(10))
    anis = GaussianMap.from_points(pts, cols, torch.full((10, 3), 0.1), object_ids=3, keyframe_id=0, opacity=0.9)
    assert torch.equal(anis.object_ids, torch.full((10,), 3))
    torch.testing.assert_close(anis.opacities, torch.full((10,), 0.9))
    # The map owns its tensors: editing the input does not change it.
    pts[0] = 100.0
    assert m.means[0, 0] != 100.0
    with pytest.raises(ValueError, match="scales"):
        GaussianMap.from_points(pts, cols, torch.zeros(10), 0, 0)
    with pytest.raises(ValueError, match="scales must have shape"):
        GaussianMap.from_points(pts, cols, torch.ones(9), 0, 0)
    with pytest.raises(ValueError, match="opacity"):
        GaussianMap.from_points(pts, cols, torch.ones(10), 0, 0, opacity=1.0)


@pytest.mark.parametrize(
    "field, bad, message",
    [
        ("means", torch.zeros(5, 2), r"GaussianMap.means has shape \(5, 2\)"),
        ("quats", torch.zeros(4, 4), r"GaussianMap.quats has shape \(4, 4\), expected \(5, 4\)"),
        ("opacity_logits", torch.zeros(5, 1), "GaussianMap.opacity_logits has shape"),
        ("object_ids", torch.zeros(5, dtype=torch.int32), "GaussianMap.object_ids must be int64"),
        ("colors", torch.zeros(5, 3, dtype=torch.float64), "GaussianMap.colors has dtype torch.float64"),
    ],
)
def test_validate_names_the_field(field: str, bad: torch.Tensor, message: str) -> None:
    m = random_map(5)
    setattr(m, field, bad)
    with pytest.raises(ValueError, match=message):
        m.validate()


def test_prune_select_add() -> None:
    m = random_map(20)
    original = m.clone()
    mask = torch.zeros(20, dtype=torch.bool)
    mask[[1, 5, 7]] = True

    sub = m.select(mask)
    assert len(sub) == 3
    torch.testing.assert_close(sub.means, original.means[mask])
    sub.means += 1.0  # a copy: the map is unaffected
    torch.testing.assert_close(m.means, original.means)

    assert m.prune(mask) == 3
    assert len(m) == 17
    m.validate()
    assert_maps_equal(m, original.select(~mask))
    assert m.prune(torch.zeros(17, dtype=torch.bool)) == 0

    m.add(original.select(mask))
    assert len(m) == 20
    torch.testing.assert_close(m.means[17:], original.means[mask])
    assert torch.equal(m.object_ids[17:], original.object_ids[mask])

    with pytest.raises(ValueError, match="bool tensor of shape"):
        m.prune(torch.zeros(19, dtype=torch.bool))
    with pytest.raises(ValueError, match="bool tensor of shape"):
        m.select(torch.zeros(20, dtype=torch.int64))
    with pytest.raises(ValueError, match="float64"):
        m.add(random_map(3, dtype=torch.float64))


def test_add_to_empty_and_prune_everything() -> None:
    m = GaussianMap.empty()
    m.add(random_map(4))
    assert len(m) == 4
    assert m.prune(torch.ones(4, dtype=torch.bool)) == 4
    assert len(m) == 0
    m.validate()


def test_select_objects() -> None:
    m = random_map(30)
    mask = m.select_objects([2, 4])
    assert mask.dtype == torch.bool and mask.shape == (30,)
    assert torch.equal(mask, (m.object_ids == 2) | (m.object_ids == 4))
    assert torch.equal(m.select_objects(torch.tensor([3])), m.object_ids == 3)
    assert not m.select_objects([]).any()


def test_parameters_and_requires_grad_survive_edits() -> None:
    m = random_map(8)
    params = m.parameters()
    assert list(params) == ["means", "log_scales", "quats", "colors", "opacity_logits"]
    for t in params.values():
        t.requires_grad_(True)
    torch.optim.Adam(list(params.values()), lr=1e-3)  # builds without complaint
    m.prune(m.object_ids == m.object_ids[0])
    m.add(random_map(2, seed=1))
    for name, t in m.parameters().items():
        assert t.is_leaf and t.requires_grad, name
    assert not m.object_ids.requires_grad


def test_to_and_clone() -> None:
    m = random_map(6)
    m64 = m.to(dtype=torch.float64)
    assert m64.means.dtype == torch.float64 and m64.object_ids.dtype == torch.int64
    m64.validate()
    assert m.to("cpu").device == m.device
    c = m.clone()
    c.colors[:] = 0
    assert m.colors.abs().sum() > 0
    assert "N=6" in repr(m)


# ------------------------------------------------------------------ PLY


def test_ply_round_trip(tmp_path: Path) -> None:
    m = random_map(200)
    path = save_ply(m, tmp_path / "maps" / "map.ply")
    assert path.is_file() and not (tmp_path / "maps" / "map.ply.tmp").exists()
    back = load_ply(path)
    assert_maps_equal(back, m)
    assert back.dtype == torch.float32


def test_ply_round_trip_float64_map(tmp_path: Path) -> None:
    m = random_map(10, dtype=torch.float64)
    back = load_ply(save_ply(m, tmp_path / "m.ply"), dtype=torch.float64)
    assert back.dtype == torch.float64
    assert_maps_equal(back, m, atol=1e-6)


def test_ply_header_and_conventions(tmp_path: Path) -> None:
    m = random_map(40)
    path = save_ply(m, tmp_path / "map.ply")
    ply = PlyData.read(str(path))
    assert ply.header.startswith("ply\nformat binary_little_endian 1.0")
    vertex = ply["vertex"]
    assert tuple(p.name for p in vertex.properties) == PLY_PROPERTIES
    assert PLY_PROPERTIES == (
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
        "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3", "object_id", "keyframe_id",
    )  # fmt: skip
    types = {p.name: p.val_dtype for p in vertex.properties}
    assert all(types[p] in ("f4", "<f4", "float32", "float") for p in PLY_PROPERTIES[:17]), types
    assert types["object_id"] in ("i4", "<i4", "int32", "int") and types["keyframe_id"] == types["object_id"]

    assert SH_C0 == pytest.approx(1.0 / (2.0 * np.sqrt(np.pi)), abs=1e-16)
    rgb = m.colors.numpy()
    f_dc = np.stack([vertex[f"f_dc_{k}"] for k in range(3)], -1)
    np.testing.assert_allclose(f_dc, (rgb - 0.5) / SH_C0, rtol=1e-6, atol=1e-6)
    # opacity is stored as the logit of the opacity the map renders with.
    np.testing.assert_allclose(vertex["opacity"], torch.logit(m.opacities.double()).numpy(), rtol=1e-5, atol=1e-5)
    scales = np.stack([vertex[f"scale_{k}"] for k in range(3)], -1)
    np.testing.assert_allclose(scales, np.log(m.scales.numpy()), rtol=1e-6, atol=1e-6)
    rot = np.stack([vertex[f"rot_{k}"] for k in range(4)], -1)
    np.testing.assert_array_equal(rot, m.quats.numpy())  # (w, x, y, z), unchanged
    np.testing.assert_array_equal(np.stack([vertex[n] for n in ("nx", "ny", "nz")], -1), 0.0)
    np.testing.assert_array_equal(vertex["object_id"], m.object_ids.numpy())
    np.testing.assert_array_equal(vertex["keyframe_id"], m.keyframe_ids.numpy())


def test_empty_map_saves_and_loads(tmp_path: Path) -> None:
    back = load_ply(save_ply(GaussianMap.empty(), tmp_path / "empty.ply"))
    assert len(back) == 0
    back.validate()


def _write_foreign_ply(path: Path, props: list[str], n: int = 5) -> np.ndarray:
    """A PLY as the INRIA trainer writes it (all float32), with the given properties."""
    rng = np.random.default_rng(0)
    data = np.zeros(n, dtype=[(p, "<f4") for p in props])
    for p in props:
        data[p] = rng.normal(size=n).astype(np.float32) * 0.1
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    return data


def test_foreign_ply_without_ids_and_with_sh(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    props = [p for p in PLY_PROPERTIES if p not in ("object_id", "keyframe_id")]
    props = props[:9] + [f"f_rest_{i}" for i in range(45)] + props[9:]
    data = _write_foreign_ply(tmp_path / "inria.ply", props)
    with caplog.at_level(logging.INFO, logger="gassidy.ply"):
        m = load_ply(tmp_path / "inria.ply")
    assert "f_rest" in caplog.text
    assert len(m) == 5
    assert torch.equal(m.object_ids, torch.zeros(5, dtype=torch.int64))
    assert torch.equal(m.keyframe_ids, torch.zeros(5, dtype=torch.int64))
    np.testing.assert_allclose(m.means[:, 0].numpy(), data["x"])
    np.testing.assert_allclose(m.colors[:, 1].numpy(), data["f_dc_1"] * SH_C0 + 0.5, rtol=1e-6)
    torch.testing.assert_close(m.quats.norm(dim=-1), torch.ones(5))  # normalised on load


def test_missing_property_named(tmp_path: Path) -> None:
    props = [p for p in PLY_PROPERTIES[:17] if p != "scale_1"]
    _write_foreign_ply(tmp_path / "broken.ply", props)
    with pytest.raises(ValueError, match=r"broken\.ply.*'scale_1' is missing"):
        load_ply(tmp_path / "broken.ply")


def test_not_a_ply(tmp_path: Path) -> None:
    (tmp_path / "junk.ply").write_text("hello")
    with pytest.raises(ValueError, match=r"junk\.ply"):
        load_ply(tmp_path / "junk.ply")


def test_uids_are_unique_and_never_reused_after_prune_and_add() -> None:
    pts = torch.rand(5, 3)
    gmap = GaussianMap.from_points(pts, torch.rand(5, 3), torch.full((5,), 0.01), 0, keyframe_id=0)
    assert gmap.uids.tolist() == [0, 1, 2, 3, 4]
    removed = gmap.prune(torch.tensor([False, False, False, True, True]))
    assert removed == 2 and gmap.uids.tolist() == [0, 1, 2]
    new = GaussianMap.from_points(torch.rand(3, 3), torch.rand(3, 3), torch.full((3,), 0.01), 7, keyframe_id=1)
    gmap.add(new)
    # 3 and 4 were pruned: the new Gaussians get 5, 6, 7, not 3, 4, 5.
    assert gmap.uids.tolist() == [0, 1, 2, 5, 6, 7]
    copy = gmap.select(gmap.object_ids == 7)
    assert copy.uids.tolist() == [5, 6, 7]
    copy.add(new)
    assert copy.uids.tolist() == [5, 6, 7, 8, 9, 10]
    assert gmap.clone().uids.tolist() == gmap.uids.tolist()
