"""Analytic ray casting of a scene made of boxes, ellipsoids and capsules (numpy).

World frame: metres, z up, floor at z = 0. Camera frame: OpenCV (x right, y down,
z forward). Each pixel's ray direction is built with a camera-frame z component of 1,
so the ray parameter of a hit *is* the z-depth (not the ray length). Pixel column u is
sampled at x = u (pixel centres at integers, as gassidy_core.camera says).

Every primitive lives in its own local frame (``pose``: local-to-world 4x4); rays are
moved into that frame, intersected with the canonical shape, and the nearest hit wins.
Shading is Lambertian from fixed directional lights, a function of the world normal
only, so a surface point has the same colour from every viewpoint.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gassidy_core.camera import Intrinsics
from gassidy_core.data.synthetic.textures import Material, albedo

# fixed lights (unit vectors towards the light) and their weights; ambient term keeps
# surfaces facing away from both lights textured rather than black
_LIGHTS = np.array([[0.35, -0.45, 0.82], [-0.6, 0.55, 0.45], [0.2, 0.9, -0.3]], np.float32)
_LIGHTS /= np.linalg.norm(_LIGHTS, axis=1, keepdims=True)
_LIGHT_W = np.array([0.5, 0.25, 0.1], np.float32)
_AMBIENT = 0.38
_EPS = 1e-4


@dataclass
class Primitive:
    """One solid. ``kind``: "room" (an axis-aligned box seen from inside), "box",
    "ellipsoid" or "capsule". ``size``: half extents (room, box), semi-axes (ellipsoid)
    or (length, radius, 0) for a capsule whose axis runs from local (0,0,0) to (0,0,L).
    ``material``: one Material, or for a room six, one per face in the order
    (-x, +x, -y, +y, -z, +z). ``object_id``: 0 = background, else the instance id."""

    kind: str
    size: np.ndarray
    pose: np.ndarray
    material: Material | tuple[Material, ...]
    object_id: int = 0
    name: str = ""

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """World centre (3,) and radius of a sphere that contains the primitive."""
        size = np.asarray(self.size, np.float64)
        if self.kind == "capsule":
            length, radius = size[0], size[1]
            centre = self.pose[:3, :3] @ np.array([0.0, 0.0, length / 2]) + self.pose[:3, 3]
            return centre, length / 2 + radius
        return self.pose[:3, 3].copy(), float(np.linalg.norm(size) if self.kind != "ellipsoid" else size.max())


@dataclass
class RenderOutput:
    """rgb float32 [H, W, 3] in [0, 1] (shaded albedo); depth float32 [H, W] z-depth in
    metres (inf where nothing was hit); ids int32 [H, W] object id (0 = background);
    normals float32 [H, W, 3] world unit normals; cos_incidence float32 [H, W] |cos| of
    the angle between the ray and the normal (0 = grazing)."""

    rgb: np.ndarray
    depth: np.ndarray
    ids: np.ndarray
    normals: np.ndarray
    cos_incidence: np.ndarray
    extra: dict = field(default_factory=dict)


_RAY_CACHE: dict[tuple, np.ndarray] = {}


def camera_rays(K: Intrinsics) -> np.ndarray:
    """float32 [H, W, 3] camera-frame ray directions ((u - cx)/fx, (v - cy)/fy, 1)."""
    key = (K.fx, K.fy, K.cx, K.cy, K.width, K.height)
    rays = _RAY_CACHE.get(key)
    if rays is None:
        u = (np.arange(K.width, dtype=np.float64) - K.cx) / K.fx
        v = (np.arange(K.height, dtype=np.float64) - K.cy) / K.fy
        rays = np.empty((K.height, K.width, 3), np.float32)
        rays[..., 0] = u[None, :]
        rays[..., 1] = v[:, None]
        rays[..., 2] = 1.0
        _RAY_CACHE.clear()
        _RAY_CACHE[key] = rays
    return rays


# ----------------------------------------------------------------------------- intersection
# All take o (3,) float64 and d [N, 3] float32 in the local frame and return t [N] (inf = miss).

def _slabs(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o).astype(np.float32) * inv
        t2 = (half - o).astype(np.float32) * inv
    lo = np.fmin(t1, t2)
    hi = np.fmax(t1, t2)
    return lo, hi


def intersect_box(o, d, half):
    lo, hi = _slabs(o, d, half)
    # explicit 3-way max/min: much faster than reductions over a length-3 axis
    t_near = np.maximum(np.maximum(lo[:, 0], lo[:, 1]), lo[:, 2])
    t_far = np.minimum(np.minimum(hi[:, 0], hi[:, 1]), hi[:, 2])
    hit = (t_near <= t_far) & (t_near > _EPS)
    return np.where(hit, t_near, np.float32(np.inf))


def intersect_room(o, d, half):
    """Exit distance of a ray starting inside the box."""
    _, hi = _slabs(o, d, half)
    return np.minimum(np.minimum(hi[:, 0], hi[:, 1]), hi[:, 2])


def intersect_ellipsoid(o, d, semi):
    inv = (1.0 / np.asarray(semi, np.float64)).astype(np.float32)
    os_ = (o * inv).astype(np.float32)
    ds = d * inv
    a = np.einsum("ij,ij->i", ds, ds)
    b = ds @ os_
    c = np.float32(os_ @ os_ - 1.0)
    h = b * b - a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(h)) / a
    return np.where((h > 0) & (t > _EPS), t, np.float32(np.inf))


def intersect_capsule(o, d, size):
    """Capsule = points within ``radius`` of the segment (0,0,0)-(0,0,L) (iq's method,
    with a non-normalised direction)."""
    length, r = float(size[0]), float(size[1])
    o32 = o.astype(np.float32)
    rdrd = np.einsum("ij,ij->i", d, d)
    baba = np.float32(length * length)
    bard = length * d[:, 2]
    baoa = np.float32(length * o[2])
    rdoa = d @ o32
    oaoa = np.float32(o @ o)
    A = baba * rdrd - bard * bard
    B = baba * rdoa - baoa * bard
    C = baba * oaoa - baoa * baoa - np.float32(r * r) * baba
    h = B * B - A * C
    out = np.full(d.shape[0], np.inf, np.float32)
    ok = h >= 0  # a ray missing the infinite cylinder misses the capsule too
    if not ok.any():
        return out
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-B[ok] - np.sqrt(h[ok])) / A[ok]
    y = baoa + t * bard[ok]
    body = (y > 0) & (y < baba) & (t > _EPS)
    # caps: the sphere at whichever end the cylinder hit lies beyond
    end = np.where(y <= 0, 0.0, length).astype(np.float32)
    dk = d[ok]
    oc = np.empty_like(dk)
    oc[:, 0] = o32[0]
    oc[:, 1] = o32[1]
    oc[:, 2] = o32[2] - end
    b2 = np.einsum("ij,ij->i", dk, oc)
    c2 = np.einsum("ij,ij->i", oc, oc) - np.float32(r * r)
    h2 = b2 * b2 - rdrd[ok] * c2
    with np.errstate(invalid="ignore"):
        tc = (-b2 - np.sqrt(h2)) / rdrd[ok]
    cap = ~body & (h2 > 0) & (tc > _EPS)
    res = np.where(body, t, np.where(cap, tc, np.float32(np.inf)))
    out[ok] = res
    return out


_INTERSECT = {
    "room": intersect_room,
    "box": intersect_box,
    "ellipsoid": intersect_ellipsoid,
    "capsule": intersect_capsule,
}


# ----------------------------------------------------------------------------- surface
def _surface(prim: Primitive, p: np.ndarray, d: np.ndarray):
    """Local normals [N, 3], surface coordinates s, t [N] and the material index per hit
    (room faces have their own materials) at local hit points p [N, 3]."""
    size = np.asarray(prim.size, np.float32)
    n = np.zeros_like(p)
    face = None
    if prim.kind in ("box", "room"):
        # the face is the axis along which the hit point is closest to the boundary
        rel = np.abs(np.abs(p) - size)
        axis = rel.argmin(axis=1)
        sign = np.sign(p[np.arange(len(p)), axis])
        sign[sign == 0] = 1.0
        if prim.kind == "room":
            n[np.arange(len(p)), axis] = -sign  # normals point into the room
        else:
            n[np.arange(len(p)), axis] = sign
        # (s, t) = the two other coordinates, t vertical (z) on vertical faces
        s = np.where(axis == 0, p[:, 1], p[:, 0])
        t = np.where(axis == 2, p[:, 1], p[:, 2])
        face = 2 * axis + (sign > 0)
    elif prim.kind == "ellipsoid":
        n = p / (size * size)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        s = np.arctan2(p[:, 1], p[:, 0]) * float(size[:2].mean())
        t = p[:, 2]
    elif prim.kind == "capsule":
        q = np.clip(p[:, 2], 0.0, float(size[0]))
        n = p.copy()
        n[:, 2] -= q
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        s = np.arctan2(p[:, 1], p[:, 0]) * float(size[1])
        t = p[:, 2]
    else:
        raise ValueError(f"unknown primitive kind {prim.kind!r}")
    return n, s, t, face


def screen_rect(prim: Primitive, w2c: np.ndarray, K: Intrinsics) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (v0, v1, u0, u1), end-exclusive, that contains the primitive's
    projection (from its bounding sphere); None when it is wholly behind the camera."""
    if prim.kind == "room":
        return 0, K.height, 0, K.width
    centre, radius = prim.bounding_sphere()
    x, y, z = w2c[:3, :3] @ centre + w2c[:3, 3]
    if z + radius <= 0.01:
        return None
    if z - radius <= 0.05:
        return 0, K.height, 0, K.width
    # X/Z over the box [x±r] x [z±r] (which contains the sphere) peaks at its corners
    zs = np.array([z - radius, z + radius])
    us = np.concatenate([(x - radius) / zs, (x + radius) / zs]) * K.fx + K.cx
    vs = np.concatenate([(y - radius) / zs, (y + radius) / zs]) * K.fy + K.cy
    u0 = max(int(np.floor(us.min())), 0)
    u1 = min(int(np.ceil(us.max())) + 1, K.width)
    v0 = max(int(np.floor(vs.min())), 0)
    v1 = min(int(np.ceil(vs.max())) + 1, K.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def render(prims: list[Primitive], c2w: np.ndarray, K: Intrinsics) -> RenderOutput:
    """Ray-cast ``prims`` from the camera ``c2w`` (4x4 camera-to-world) with intrinsics K."""
    H, W = K.height, K.width
    R = c2w[:3, :3].astype(np.float32)
    origin = c2w[:3, 3].astype(np.float64)
    w2c = np.linalg.inv(c2w)
    rays_w = camera_rays(K) @ R.T  # [H, W, 3] world directions, camera z component 1
    t_best = np.full((H, W), np.inf, np.float32)
    winner = np.full((H, W), -1, np.int32)

    for i, prim in enumerate(prims):
        rect = screen_rect(prim, w2c, K)
        if rect is None:
            continue
        v0, v1, u0, u1 = rect
        Rl = prim.pose[:3, :3]
        d_local = rays_w[v0:v1, u0:u1].reshape(-1, 3) @ Rl.astype(np.float32)  # = (Rl^T d)^T
        o_local = Rl.T @ (origin - prim.pose[:3, 3])
        t = _INTERSECT[prim.kind](o_local, d_local, np.asarray(prim.size, np.float64)).reshape(v1 - v0, u1 - u0)
        sub_t = t_best[v0:v1, u0:u1]
        closer = t < sub_t
        sub_t[closer] = t[closer]
        winner[v0:v1, u0:u1][closer] = i

    rgb = np.zeros((H * W, 3), np.float32)
    normals = np.zeros((H * W, 3), np.float32)
    ids = np.zeros(H * W, np.int32)
    flat_w = winner.ravel()
    flat_t = t_best.ravel()
    flat_rays = rays_w.reshape(-1, 3)
    counts = np.bincount(flat_w + 1, minlength=len(prims) + 1)
    order = np.argsort(flat_w, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    for i in np.nonzero(counts[1:])[0]:
        prim = prims[i]
        idx = order[starts[i + 1]:starts[i + 2]]
        Rl = prim.pose[:3, :3].astype(np.float32)
        d_local = flat_rays[idx] @ Rl
        o_local = (Rl.T @ (origin - prim.pose[:3, 3])).astype(np.float32)
        p_local = o_local + flat_t[idx, None] * d_local
        n_local, s, t, face = _surface(prim, p_local, d_local)
        if isinstance(prim.material, tuple):
            col = np.empty((len(idx), 3), np.float32)
            for f in np.unique(face):
                sel = face == f
                col[sel] = albedo(prim.material[int(f)], s[sel], t[sel])
        else:
            col = albedo(prim.material, s, t)
        n_world = n_local @ Rl.T
        shade = _AMBIENT + np.maximum(n_world @ _LIGHTS.T, 0.0) @ _LIGHT_W
        rgb[idx] = col * shade[:, None]
        normals[idx] = n_world
        ids[idx] = prim.object_id

    ray_len = np.linalg.norm(flat_rays, axis=1)
    cos_inc = np.abs(np.einsum("ij,ij->i", normals, flat_rays)) / ray_len
    return RenderOutput(
        rgb=np.clip(rgb, 0.0, 1.0).reshape(H, W, 3),
        depth=t_best,
        ids=ids.reshape(H, W),
        normals=normals.reshape(H, W, 3),
        cos_incidence=cos_inc.reshape(H, W).astype(np.float32),
    )
