"""What the synthetic room contains: the room, its furniture, and the object models
(chair, box, person) as lists of primitives with their materials.

The room spans x in [-2.5, 2.5], y in [-2, 2], z in [0, 2.8] (metres, z up). The
camera usually stands near y = -1.5 looking towards +y, where the action is.
"""
from __future__ import annotations

import numpy as np

from gassidy_core.data.synthetic.motion import BODY, make_pose, rot_z
from gassidy_core.data.synthetic.scene import Primitive
from gassidy_core.data.synthetic.textures import Material

ROOM_HALF = np.array([2.5, 2.0, 1.4])
ROOM_CENTRE = np.array([0.0, 0.0, 1.4])


class MaterialBank:
    """Materials whose noise lattices derive from the sequence seed (so another seed
    gives other textures) and a per-material index (so surfaces differ)."""

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._count = 0
        self.rng = np.random.default_rng([self.seed, 101])

    def make(self, color_a, color_b, **kw) -> Material:
        self._count += 1
        jitter = self.rng.uniform(-0.04, 0.04, 3)  # seed-dependent tint
        a = tuple(float(np.clip(c + j, 0, 1)) for c, j in zip(color_a, jitter))
        b = tuple(float(np.clip(c + j, 0, 1)) for c, j in zip(color_b, jitter))
        return Material(a, b, seed=self.seed * 1000 + self._count, **kw)


def _box(centre, half, mat, yaw: float = 0.0, object_id: int = 0, name: str = "") -> Primitive:
    return Primitive("box", np.asarray(half, float), make_pose(rot_z(yaw), centre), mat, object_id, name)


def room_and_furniture(bank: MaterialBank) -> list[Primitive]:
    """Static background primitives (object id 0): room shell, table with monitors,
    a shelf with books, wall posters and partition panels."""
    # contrasty enough that photometric tracking has gradients at every scale
    wall = bank.make((0.86, 0.80, 0.70), (0.50, 0.46, 0.40), noise_freq=1.5, octaves=6,
                     pattern="boards", period=0.9, pattern_strength=0.45, color_c=(0.35, 0.32, 0.3))
    wall2 = bank.make((0.80, 0.82, 0.84), (0.42, 0.46, 0.52), noise_freq=2.0, octaves=6,
                      pattern="stripes", period=0.45, pattern_strength=0.25, color_c=(0.35, 0.38, 0.45))
    floor = bank.make((0.62, 0.60, 0.58), (0.42, 0.40, 0.40), noise_freq=2.5, octaves=5,
                      pattern="tiles", period=0.5, pattern_strength=0.6, color_c=(0.25, 0.24, 0.24))
    ceiling = bank.make((0.85, 0.85, 0.82), (0.65, 0.66, 0.64), noise_freq=1.2, octaves=4,
                        pattern="tiles", period=0.6, pattern_strength=0.5, color_c=(0.35, 0.35, 0.36))
    # face order (-x, +x, -y, +y, -z, +z)
    room = Primitive("room", ROOM_HALF.copy(), make_pose(np.eye(3), ROOM_CENTRE),
                     (wall2, wall2, wall, wall, floor, ceiling), 0, "room")
    prims = [room]

    wood = bank.make((0.74, 0.56, 0.36), (0.55, 0.38, 0.22), noise_freq=3.0, octaves=4, stretch=(0.12, 3.0))
    metal = bank.make((0.62, 0.62, 0.64), (0.45, 0.45, 0.48), noise_freq=8.0, octaves=3)
    # table against the back wall (top at 0.75 m)
    prims.append(_box([-0.4, 1.6, 0.735], [0.85, 0.35, 0.02], wood, name="table_top"))
    for sx in (-1, 1):
        for sy in (-1, 1):
            prims.append(_box([-0.4 + sx * 0.78, 1.6 + sy * 0.3, 0.36], [0.025, 0.025, 0.36], metal, name="table_leg"))
    screen = bank.make((0.10, 0.10, 0.12), (0.22, 0.22, 0.26), noise_freq=4.0, octaves=4,
                       pattern="stripes", period=0.12, pattern_strength=0.25, color_c=(0.3, 0.32, 0.4))
    frame = bank.make((0.3, 0.3, 0.32), (0.15, 0.15, 0.16), noise_freq=6.0, octaves=3)
    prims.append(_box([-0.85, 1.7, 1.0], [0.27, 0.03, 0.18], screen, yaw=0.1, name="monitor"))
    prims.append(_box([-0.85, 1.72, 0.8], [0.08, 0.06, 0.05], frame, name="monitor_foot"))
    prims.append(_box([0.15, 1.7, 1.02], [0.3, 0.03, 0.2], screen, yaw=-0.12, name="monitor"))
    prims.append(_box([0.15, 1.72, 0.8], [0.08, 0.06, 0.05], frame, name="monitor_foot"))
    keyb = bank.make((0.85, 0.85, 0.85), (0.6, 0.6, 0.62), noise_freq=10.0, octaves=2,
                     pattern="checker", period=0.025, pattern_strength=0.5, color_c=(0.2, 0.2, 0.2))
    prims.append(_box([-0.55, 1.45, 0.765], [0.22, 0.07, 0.012], keyb, name="keyboard"))

    # partition panels behind the table (like TUM's office cubicles)
    panel = bank.make((0.80, 0.64, 0.44), (0.52, 0.40, 0.26), noise_freq=3.0, octaves=6,
                      pattern="plaid", period=0.07, pattern_strength=0.15, color_c=(0.5, 0.38, 0.25))
    prims.append(_box([-0.4, 1.92, 0.8], [1.3, 0.03, 0.8], panel, name="partition"))

    # shelf at the right wall with books
    shelf_mat = bank.make((0.35, 0.3, 0.28), (0.22, 0.18, 0.16), noise_freq=5.0, octaves=4, stretch=(3.0, 0.2))
    sx0, sy0 = 2.25, 0.6
    prims.append(_box([sx0, sy0 - 0.6, 0.9], [0.2, 0.02, 0.9], shelf_mat, name="shelf_side"))
    prims.append(_box([sx0, sy0 + 0.6, 0.9], [0.2, 0.02, 0.9], shelf_mat, name="shelf_side"))
    for h in (0.02, 0.6, 1.2, 1.78):
        prims.append(_box([sx0, sy0, h], [0.2, 0.6, 0.02], shelf_mat, name="shelf_board"))
    rng = np.random.default_rng([bank.seed, 202])
    for level in (0.04, 0.62, 1.22):
        y = sy0 - 0.55
        while y < sy0 + 0.45:
            w = rng.uniform(0.04, 0.12)
            hgt = rng.uniform(0.18, 0.32)
            col = tuple(rng.uniform(0.1, 0.85, 3))
            book = bank.make(col, tuple(0.7 * c for c in col), noise_freq=12.0, octaves=2,
                             pattern="stripes", period=0.05, pattern_strength=0.3, color_c=(0.9, 0.9, 0.85))
            prims.append(_box([sx0 + rng.uniform(-0.03, 0.03), y + w / 2, level + hgt / 2], [0.15, w / 2 - 0.004, hgt / 2], book, name="book"))
            y += w + rng.uniform(0.0, 0.06)

    # posters on the side walls and a cabinet on the left
    for (cx, cy, cz, yaw, hw, hh, pat) in ((-2.49, -0.3, 1.5, np.pi / 2, 0.35, 0.45, "checker"),
                                          (-2.49, 1.0, 1.3, np.pi / 2, 0.25, 0.3, "stripes"),
                                          (1.2, 1.99, 1.9, 0.0, 0.4, 0.3, "plaid")):
        poster = bank.make(tuple(rng.uniform(0.3, 0.9, 3)), tuple(rng.uniform(0.05, 0.5, 3)), noise_freq=6.0,
                           octaves=4, pattern=pat, period=0.08, pattern_strength=0.5, color_c=tuple(rng.uniform(0, 1, 3)))
        prims.append(_box([cx, cy, cz], [hw, 0.005, hh], poster, yaw=yaw, name="poster"))
    cabinet = bank.make((0.55, 0.6, 0.66), (0.4, 0.45, 0.5), noise_freq=3.0, octaves=4,
                        pattern="boards", period=0.3, pattern_strength=0.4, color_c=(0.2, 0.22, 0.25))
    prims.append(_box([-2.2, -1.2, 0.55], [0.28, 0.45, 0.55], cabinet, name="cabinet"))
    return prims


def chair(bank: MaterialBank, xy, yaw: float, object_id: int) -> list[Primitive]:
    """A wooden chair with metal legs (like the TUM office chairs), facing +x of yaw."""
    seat = bank.make((0.86, 0.66, 0.32), (0.70, 0.50, 0.22), noise_freq=3.0, octaves=4, stretch=(0.15, 2.5))
    legs = bank.make((0.75, 0.75, 0.78), (0.55, 0.55, 0.58), noise_freq=10.0, octaves=2)
    T = make_pose(rot_z(yaw), [xy[0], xy[1], 0.0])
    parts = [([0.0, 0.0, 0.46], [0.22, 0.21, 0.018], seat, "seat"),
             ([-0.2, 0.0, 0.78], [0.018, 0.21, 0.16], seat, "back")]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(([sx * 0.19, sy * 0.18, 0.225], [0.014, 0.014, 0.225], legs, "leg"))
    parts.append(([-0.2, 0.19, 0.56], [0.012, 0.012, 0.1], legs, "back_post"))
    parts.append(([-0.2, -0.19, 0.56], [0.012, 0.012, 0.1], legs, "back_post"))
    out = []
    for c, h, m, name in parts:
        out.append(Primitive("box", np.asarray(h, float), T @ make_pose(np.eye(3), c), m, object_id, f"chair_{name}"))
    return out


def box_object(bank: MaterialBank, object_id: int) -> tuple[list[Primitive], list[np.ndarray]]:
    """A cardboard box: primitives at the origin plus their local offsets (the box's
    pose is applied per frame by the caller)."""
    card = bank.make((0.72, 0.55, 0.36), (0.55, 0.40, 0.25), noise_freq=5.0, octaves=4,
                     pattern="stripes", period=0.25, pattern_strength=0.3, color_c=(0.3, 0.25, 0.2))
    tape = bank.make((0.85, 0.82, 0.7), (0.7, 0.68, 0.6), noise_freq=12.0, octaves=2)
    parts = [Primitive("box", np.array([0.28, 0.2, 0.18]), np.eye(4), card, object_id, "box"),
             Primitive("box", np.array([0.285, 0.03, 0.182]), np.eye(4), tape, object_id, "box_tape")]
    offsets = [make_pose(np.eye(3), [0, 0, 0.18]), make_pose(np.eye(3), [0, 0, 0.18])]
    return parts, offsets


# person: part name -> (kind, size) ; sizes: capsule (length, radius, 0), ellipsoid semi-axes
_PERSON_SHAPES = {
    "pelvis": ("ellipsoid", (0.12, 0.17, 0.11)),
    "torso": ("ellipsoid", (0.13, 0.19, 0.3)),
    "neck": ("capsule", (0.08, 0.05, 0.0)),
    "head": ("ellipsoid", (0.1, 0.085, 0.12)),
    "hair": ("ellipsoid", (0.1, 0.088, 0.1)),
    "thigh_l": ("capsule", (BODY["thigh"], BODY["thigh_r"], 0.0)),
    "thigh_r": ("capsule", (BODY["thigh"], BODY["thigh_r"], 0.0)),
    "shin_l": ("capsule", (BODY["shin"], BODY["shin_r"], 0.0)),
    "shin_r": ("capsule", (BODY["shin"], BODY["shin_r"], 0.0)),
    "foot_l": ("ellipsoid", (0.13, 0.05, 0.04)),
    "foot_r": ("ellipsoid", (0.13, 0.05, 0.04)),
    "upper_arm_l": ("capsule", (BODY["upper_arm"], BODY["upper_arm_r"], 0.0)),
    "upper_arm_r": ("capsule", (BODY["upper_arm"], BODY["upper_arm_r"], 0.0)),
    "forearm_l": ("capsule", (BODY["forearm"], BODY["forearm_r"], 0.0)),
    "forearm_r": ("capsule", (BODY["forearm"], BODY["forearm_r"], 0.0)),
}


def person_look(bank: MaterialBank, rng: np.random.Generator) -> dict[str, Material]:
    """Materials per body part: a patterned shirt, trousers, skin, hair, shoes."""
    shirt_a = tuple(rng.uniform(0.15, 0.8, 3))
    shirt = bank.make(shirt_a, tuple(0.6 * c for c in shirt_a), noise_freq=8.0, octaves=3,
                      pattern=str(rng.choice(["plaid", "stripes", "checker"])), period=float(rng.uniform(0.04, 0.09)),
                      pattern_strength=0.55, color_c=tuple(rng.uniform(0.05, 0.95, 3)))
    trousers = bank.make(tuple(rng.uniform(0.15, 0.45, 3)), (0.1, 0.1, 0.14), noise_freq=10.0, octaves=3)
    skin = bank.make((0.85, 0.66, 0.55), (0.72, 0.52, 0.42), noise_freq=15.0, octaves=2)
    hair = bank.make(tuple(rng.uniform(0.05, 0.5) * np.array([1.0, 0.8, 0.55])), (0.05, 0.04, 0.03), noise_freq=25.0, octaves=2)
    shoes = bank.make((0.12, 0.12, 0.13), (0.3, 0.3, 0.32), noise_freq=15.0, octaves=2)
    look = {}
    for part in _PERSON_SHAPES:
        if part.startswith(("torso", "upper_arm")):
            look[part] = shirt
        elif part.startswith(("pelvis", "thigh", "shin")):
            look[part] = trousers
        elif part.startswith("foot"):
            look[part] = shoes
        elif part == "hair":
            look[part] = hair
        else:
            look[part] = skin
    return look


def person_primitives(part_poses: dict[str, np.ndarray], look: dict[str, Material], object_id: int) -> list[Primitive]:
    """The figure's primitives at the given part poses (from motion.walker_part_poses)."""
    out = []
    for part, (kind, size) in _PERSON_SHAPES.items():
        out.append(Primitive(kind, np.asarray(size, float), part_poses[part], look[part], object_id, f"person_{part}"))
    return out
