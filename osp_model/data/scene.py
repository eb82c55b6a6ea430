"""Procedural street scenes as analytic primitives, and their voxelisation.

World frame: x roughly along the road, y left, z up, metres, flat ground at z = 0. The road
centreline is y = f(x), a sum of gentle sinusoids; the lateral offset of a point from it is
d(x, y) = (y - f(x)) cos(theta(x)) with theta = atan f'(x). That is exact on straight stretches
and off by O(curvature * d^2) on curves, but it is *the* definition: placement, the renderer
and the voxeliser all classify the ground with `Road.ground_class`, so they always agree.

Everything above the ground is a primitive: an oriented box, a vertical elliptic cylinder or
an ellipsoid, each turned about z by a yaw, with one Occ3D class. Primitives belong to
objects (a car is a body and a cabin); an object is either static or follows the road at
a lateral offset and a constant speed along x, as traffic in a lane or a pedestrian on a
sidewalk does.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..classes import CLASS_INDEX, FREE
from ..grid import GRID_SHAPE, SCENE_RANGE, VOXEL_SIZE

FRAME_RATE = 12.0  # Hz, the nuScenes camera rate
KEYFRAME_INTERVAL = 6  # every 6th frame is a 2 Hz keyframe (an annotated sample)
CONTENT_MARGIN = 170.0  # metres of world built beyond both ends of the ego's route
EGO_GAP = 14.0  # metres of free road ahead of the ego in its lane, unless make_scene draws it
# Sidewalk cross-section, from the kerb (|d| = e1) out: street furniture (poles, trees,
# parked two-wheelers) up to e1 + 1.25, two walking lanes at these offsets, and a back
# strip (clutter, people standing) along the sidewalk's back edge e2. Sidewalks are at
# least 3 m wide, so the zones never overlap.
WALK_LANES = (1.55, 2.2)

KIND_BOX, KIND_CYLINDER, KIND_ELLIPSOID = 0, 1, 2
# Surface patterns the renderer draws on top of a primitive's colour.
PAT_PLAIN, PAT_FACADE, PAT_BAND, PAT_STRIPES, PAT_GLASS, PAT_VEHICLE, PAT_FOLIAGE, PAT_BUS = range(8)

# Voxelisation is conservative: a sample counts as inside a primitive grown by this much
# (half the 0.2 m sample spacing, times sqrt 2 for primitives turned by a yaw), so the
# sample cell around any surface point is occupied: every voxel a surface passes through
# is, as in Occ3D where a voxel holding any lidar return is occupied. It also keeps thin
# parts (poles, bicycle frames) from slipping between samples.
VOXEL_GROW = 0.1 * math.sqrt(2.0)

C = CLASS_INDEX
GROUND_CLASSES = (C["driveable_surface"], C["other_flat"], C["sidewalk"], C["terrain"])

# Base colours (linear RGB 0..1). Distinct per class so a small network can learn them;
# instances jitter around these.
CLASS_COLORS = np.array(
    [
        (0.55, 0.40, 0.62),  # others: purple-grey clutter
        (0.86, 0.20, 0.16),  # barrier: red (white stripes by pattern)
        (0.10, 0.62, 0.82),  # bicycle: cyan
        (0.95, 0.78, 0.12),  # bus: yellow
        (0.72, 0.12, 0.12),  # car: red (instances vary)
        (0.98, 0.62, 0.04),  # construction_vehicle: orange-yellow
        (0.45, 0.10, 0.55),  # motorcycle: purple
        (0.20, 0.30, 0.78),  # pedestrian: blue clothing
        (1.00, 0.42, 0.00),  # traffic_cone: orange
        (0.55, 0.58, 0.64),  # trailer: silver
        (0.90, 0.90, 0.86),  # truck: white
        (0.27, 0.27, 0.29),  # driveable_surface: asphalt
        (0.62, 0.36, 0.28),  # other_flat: brick paving
        (0.70, 0.68, 0.62),  # sidewalk: concrete
        (0.42, 0.52, 0.22),  # terrain: grass
        (0.78, 0.66, 0.52),  # manmade: facades
        (0.15, 0.42, 0.13),  # vegetation: foliage
        (0.78, 0.84, 0.90),  # free: sky / haze
    ],
    dtype=np.float32,
)
CAR_COLORS = np.array(
    [(0.72, 0.12, 0.12), (0.15, 0.25, 0.62), (0.72, 0.72, 0.76), (0.88, 0.88, 0.90), (0.55, 0.10, 0.30)],
    dtype=np.float32,
)


@dataclass(frozen=True)
class Primitives:
    """A table of primitives (struct of arrays), all in one frame."""

    kind: np.ndarray  # (P,) int8, KIND_*
    center: np.ndarray  # (P, 3) float64
    half: np.ndarray  # (P, 3) float64 half extents (radii for cylinders/ellipsoids)
    yaw: np.ndarray  # (P,) float64, rotation about z
    cls: np.ndarray  # (P,) uint8 Occ3D class
    color: np.ndarray  # (P, 3) float32
    pattern: np.ndarray  # (P,) int8, PAT_*
    seed: np.ndarray  # (P,) uint32, texture hash seed

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    def take(self, idx: np.ndarray) -> Primitives:
        """The primitives at `idx` (indices or a bool mask)."""
        return Primitives(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))

    def transformed(self, transform: np.ndarray) -> Primitives:
        """Primitives in another frame; `transform` (4, 4) must rotate about z only."""
        r = transform[:3, :3]
        if abs(r[2, 2] - 1.0) > 1e-9:
            raise ValueError("primitives only support transforms that rotate about z")
        center = self.center @ r.T + transform[:3, 3]
        yaw = self.yaw + math.atan2(r[1, 0], r[0, 0])
        return Primitives(self.kind, center, self.half, yaw, self.cls, self.color, self.pattern, self.seed)


@dataclass(frozen=True)
class Road:
    """The road layout: centreline, cross-section and cross streets; classifies the ground."""

    amps: tuple[float, ...]
    freqs: tuple[float, ...]
    phases: tuple[float, ...]
    lane_width: float
    lanes: int  # per direction
    median: float  # full width of the central median (0: none)
    parking: tuple[float, float]  # parking-lane width on the right (d < 0) and left side
    sidewalk: tuple[float, float]
    cross_x: tuple[float, ...] = ()  # cross streets, along world y, at these x
    cross_half: tuple[float, ...] = ()
    cross_sidewalk: float = 3.0
    # Extra other_flat areas beyond a sidewalk: (x0, x1, side (-1 right / +1 left), depth).
    plazas: tuple[tuple[float, float, int, float], ...] = ()

    def center_y(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        return sum(a * np.sin(w * x + p) for a, w, p in zip(self.amps, self.freqs, self.phases, strict=False))

    def slope(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        return sum(a * w * np.cos(w * x + p) for a, w, p in zip(self.amps, self.freqs, self.phases, strict=False))

    def heading(self, x: np.ndarray) -> np.ndarray:
        return np.arctan(self.slope(x))

    def offset(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Signed lateral offset d (left positive) of world points from the centreline."""
        return (np.asarray(y, np.float64) - self.center_y(x)) / np.sqrt(1.0 + self.slope(x) ** 2)

    def point(self, x: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (X, Y) of the point at lateral offset d from the centreline point at x."""
        th = self.heading(x)
        return np.asarray(x) - d * np.sin(th), self.center_y(x) + d * np.cos(th)

    @property
    def half_width(self) -> float:
        """Centreline to the outer edge of the carriageway."""
        return self.median / 2 + self.lanes * self.lane_width

    def edges(self, side: int) -> tuple[float, float, float]:
        """|d| of the carriageway edge, the parking-lane edge and the sidewalk's back edge."""
        s = 0 if side < 0 else 1
        w = self.half_width
        e1 = w + self.parking[s]
        return w, e1, e1 + self.sidewalk[s]

    def lane_center(self, lane: int, side: int) -> float:
        """d of lane `lane` (0 = next to the centre) on `side` (-1: ego direction, +x)."""
        return side * (self.median / 2 + (lane + 0.5) * self.lane_width)

    def crossing_distance(self, x: np.ndarray) -> np.ndarray:
        """Distance along x to the nearest cross street's edge (negative inside it)."""
        x = np.asarray(x, dtype=np.float64)
        out = np.full(x.shape, np.inf)
        for xc, hc in zip(self.cross_x, self.cross_half, strict=False):
            out = np.minimum(out, np.abs(x - xc) - hc)
        return out

    def ground_class(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Occ3D class (uint8) of the ground at world (x, y), and the lateral offset d there."""
        x = np.asarray(x, dtype=np.float64)
        d = self.offset(x, y)
        a = np.abs(d)
        left = d > 0
        w = self.half_width
        e1 = np.where(left, w + self.parking[1], w + self.parking[0])
        e2 = e1 + np.where(left, self.sidewalk[1], self.sidewalk[0])
        cls = np.full(x.shape, C["terrain"], dtype=np.uint8)
        for x0, x1, side, depth in self.plazas:
            on = (x >= x0) & (x < x1) & (left == (side > 0)) & (a < e2 + depth)
            cls[on] = C["other_flat"]
        cls[a < e2] = C["sidewalk"]
        cls[a < e1] = C["other_flat"]  # parking lane
        cls[a < w] = C["driveable_surface"]
        if self.median > 0:
            cls[a < self.median / 2] = C["other_flat"]
        if self.cross_x:
            cd = self.crossing_distance(x)
            off_main = a >= w
            cls[off_main & (cd < self.cross_sidewalk) & (a >= e2)] = C["sidewalk"]
            cls[off_main & (cd < 0)] = C["driveable_surface"]
        return cls, d


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel grid in the ego frame (Occ3D: [-40,-40,-1, 40,40,5.4] at 0.4 m)."""

    lo: tuple[float, float, float]
    voxel_size: float
    dims: tuple[int, int, int]

    @classmethod
    def occ3d(cls, extent: float = 80.0) -> VoxelGrid:
        """The Occ3D-nuScenes grid, or a wider square one (extent 160: 400x400x16)."""
        n = int(round(extent / VOXEL_SIZE))
        if abs(n * VOXEL_SIZE - extent) > 1e-6:
            raise ValueError(f"extent must be a multiple of {VOXEL_SIZE} m, got {extent}")
        return cls((-extent / 2, -extent / 2, SCENE_RANGE[2]), VOXEL_SIZE, (n, n, GRID_SHAPE[2]))

    @property
    def hi(self) -> tuple[float, float, float]:
        return tuple(lo + n * self.voxel_size for lo, n in zip(self.lo, self.dims, strict=False))  # type: ignore[return-value]

    @property
    def scene_range(self) -> tuple[float, ...]:
        return tuple(self.lo) + tuple(self.hi)

    def index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer voxel indices (P, 3) of ego points and whether each is inside the grid."""
        idx = np.floor((np.asarray(points, np.float64) - np.asarray(self.lo)) / self.voxel_size).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.dims)), axis=-1)
        return idx, inside


@dataclass
class Scene:
    """A procedural scene: the road, its objects and the ego trajectory, for `num_frames` frames."""

    seed: int
    road: Road
    num_frames: int
    parts: Primitives  # centres/yaws are relative to the owning object
    part_object: np.ndarray  # (P,) index of the object each part belongs to
    obj_pose: np.ndarray  # (O, 3) static world pose (x, y, yaw)
    obj_track: np.ndarray  # (O, 4) road-following motion (x0, d, vx, flip)
    obj_moving: np.ndarray  # (O,) bool: follows obj_track instead of obj_pose
    ego_track: tuple[float, float, float]  # (x0, d, vx)
    info: dict = field(default_factory=dict)

    def time(self, frame: float) -> float:
        return frame / FRAME_RATE

    def ego_pose(self, frame: float) -> np.ndarray:
        """ego2global (4, 4) at a frame: the ego's rear axle on its lane's centreline."""
        x0, d, vx = self.ego_track
        x = x0 + vx * self.time(frame)
        px, py = self.road.point(x, d)
        yaw = float(self.road.heading(x))
        t = np.eye(4)
        t[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        t[0, 3], t[1, 3] = float(px), float(py)
        return t

    def object_poses(self, frame: float) -> np.ndarray:
        """(O, 3) world poses (x, y, yaw) of all objects at a frame."""
        pose = self.obj_pose.copy()
        m = self.obj_moving
        if m.any():
            x0, d, vx, flip = self.obj_track[m].T
            x = x0 + vx * self.time(frame)
            px, py = self.road.point(x, d)
            pose[m] = np.stack([px, py, self.road.heading(x) + flip * math.pi], axis=1)
        return pose

    def primitives_at(self, frame: float) -> Primitives:
        """All primitives at a frame, in the world frame."""
        pose = self.object_poses(frame)[self.part_object]
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        off = self.parts.center
        center = np.stack(
            [pose[:, 0] + c * off[:, 0] - s * off[:, 1], pose[:, 1] + s * off[:, 0] + c * off[:, 1], off[:, 2]], axis=1
        )
        p = self.parts
        return Primitives(p.kind, center, p.half, pose[:, 2] + p.yaw, p.cls, p.color, p.pattern, p.seed)

    def class_set(self) -> set[int]:
        """Classes of all primitives and of the ground layout (for coverage checks)."""
        out = {int(c) for c in np.unique(self.parts.cls)}
        out.add(C["driveable_surface"])
        out.add(C["sidewalk"])
        out.add(C["terrain"])
        if self.road.median > 0 or max(self.road.parking) > 0 or self.road.plazas:
            out.add(C["other_flat"])
        return out


# --------------------------------------------------------------------------- generation


class _Builder:
    """Collects objects and their parts while a scene is generated."""

    def __init__(self, rng: np.random.Generator, road: Road):
        self.rng = rng
        self.road = road
        self.parts: list[tuple] = []
        self.static: list[tuple[float, float, float]] = []
        self.track: list[tuple[float, float, float, float]] = []
        self.moving: list[bool] = []
        self.taken: dict[int, list[tuple[float, float, float, float]]] = {-1: [], 1: []}

    def reserve(self, side: int, x: float, a: float, hx: float, ha: float) -> bool:
        """Claim the sidewalk patch |x' - x| <= hx, |a' - a| <= ha (a = |d|) for a static
        object if no earlier one holds any of it."""
        for x0, x1, a0, a1 in self.taken[side]:
            if x - hx < x1 and x + hx > x0 and a - ha < a1 and a + ha > a0:
                return False
        self.taken[side].append((x - hx, x + hx, a - ha, a + ha))
        return True

    def static_object(self, x: float, y: float, yaw: float) -> int:
        self.static.append((x, y, yaw))
        self.track.append((0.0, 0.0, 0.0, 0.0))
        self.moving.append(False)
        return len(self.static) - 1

    def road_object(self, x: float, d: float, vx: float = 0.0, flip: bool = False, yaw: float = 0.0) -> int:
        """An object at lateral offset d; it follows the road if vx != 0."""
        if vx == 0.0:
            px, py = self.road.point(x, d)
            return self.static_object(
                float(px), float(py), float(self.road.heading(x)) + yaw + (math.pi if flip else 0.0)
            )
        self.static.append((0.0, 0.0, 0.0))
        self.track.append((x, d, vx, 1.0 if flip else 0.0))
        self.moving.append(True)
        return len(self.static) - 1

    def part(
        self,
        obj: int,
        kind: int,
        off,
        half,
        cls: int,
        color=None,
        pattern: int = PAT_PLAIN,
        yaw: float = 0.0,
        jitter: float = 0.12,
    ) -> None:
        base = CLASS_COLORS[cls] if color is None else np.asarray(color, np.float32)
        col = np.clip(base * self.rng.uniform(1 - jitter, 1 + jitter, 3), 0.0, 1.0)
        seed = int(self.rng.integers(0, 2**31))
        self.parts.append((obj, kind, tuple(off), tuple(half), yaw, cls, tuple(col), pattern, seed))

    def box(self, obj: int, x: float, y: float, z0: float, z1: float, hx: float, hy: float, cls: int, **kw) -> None:
        """A box standing on [z0, z1] centred at (x, y) of the object frame."""
        self.part(obj, KIND_BOX, (x, y, (z0 + z1) / 2), (hx, hy, (z1 - z0) / 2), cls, **kw)

    def cylinder(self, obj: int, x: float, y: float, z0: float, z1: float, r: float, cls: int, **kw) -> None:
        self.part(obj, KIND_CYLINDER, (x, y, (z0 + z1) / 2), (r, r, (z1 - z0) / 2), cls, **kw)

    def ellipsoid(
        self, obj: int, x: float, y: float, z: float, rx: float, ry: float, rz: float, cls: int, **kw
    ) -> None:
        self.part(obj, KIND_ELLIPSOID, (x, y, z), (rx, ry, rz), cls, **kw)

    # ----- object templates (local frame: x forward, y left, z up from the ground)

    def car(self, obj: int, length: float) -> None:
        r = self.rng
        w, h = r.uniform(1.75, 1.95), r.uniform(1.40, 1.62)
        col = CAR_COLORS[r.integers(len(CAR_COLORS))]
        self.box(obj, 0, 0, 0.15, 0.95, length / 2, w / 2, C["car"], color=col, pattern=PAT_VEHICLE)
        cab = length * r.uniform(0.45, 0.58)
        self.box(
            obj,
            -0.08 * length,
            0,
            0.95,
            h,
            cab / 2,
            w / 2 - 0.1,
            C["car"],
            color=(0.16, 0.20, 0.26),
            pattern=PAT_GLASS,
            jitter=0.05,
        )

    def truck(self, obj: int, length: float, trailer: bool = False) -> None:
        """A rigid truck, or a tractor pulling a trailer (`length` covers both)."""
        r = self.rng
        cab_col = CAR_COLORS[r.integers(len(CAR_COLORS))] * 0.5 + CLASS_COLORS[C["truck"]] * 0.5
        cab_l = 2.3
        self.box(
            obj, length / 2 - cab_l / 2, 0, 0.35, 3.1, cab_l / 2, 1.22, C["truck"], color=cab_col, pattern=PAT_VEHICLE
        )
        body_l = length - cab_l - 0.3
        x_body = length / 2 - cab_l - 0.3 - body_l / 2
        if trailer:
            self.box(obj, x_body, 0, 1.0, 3.9, body_l / 2, 1.26, C["trailer"], pattern=PAT_PLAIN)
        else:
            self.box(obj, x_body, 0, 0.5, r.uniform(3.0, 3.7), body_l / 2, 1.25, C["truck"], pattern=PAT_VEHICLE)

    def trailer(self, obj: int, length: float) -> None:
        """A parked semi-trailer (no tractor), resting on its landing legs."""
        self.box(obj, 0, 0, 1.0, 3.9, length / 2, 1.26, C["trailer"])
        self.box(obj, length / 2 - 2.2, 0, 0.0, 1.0, 0.2, 1.0, C["trailer"], color=(0.25, 0.25, 0.27))

    def bus(self, obj: int, length: float) -> None:
        self.box(obj, 0, 0, 0.3, 3.2, length / 2, 1.27, C["bus"], pattern=PAT_BUS)

    def construction_vehicle(self, obj: int, length: float) -> None:
        k = C["construction_vehicle"]
        self.box(obj, 0, 0, 0.0, 0.9, length / 2, 1.35, k, color=(0.18, 0.17, 0.16), jitter=0.05)
        self.box(obj, -0.3, 0, 0.9, 2.5, 1.5, 1.2, k, pattern=PAT_VEHICLE)
        self.box(obj, -0.9, 0.5, 2.5, 3.3, 0.6, 0.55, k, color=(0.16, 0.20, 0.26), pattern=PAT_GLASS, jitter=0.05)
        reach = self.rng.uniform(2.5, 4.0)
        self.box(obj, 1.2 + reach / 2, -0.3, 2.2, 2.7, reach / 2, 0.25, k)  # boom
        self.box(obj, 1.2 + reach, -0.3, 0.0, 2.2, 0.3, 0.25, k)  # arm down to the bucket
        self.box(obj, 1.2 + reach + 0.3, -0.3, 0.0, 0.8, 0.5, 0.6, k, color=(0.3, 0.28, 0.25))

    def motorcycle(self, obj: int, ridden: bool) -> None:
        k = C["motorcycle"]
        self.box(obj, 0, 0, 0.25, 1.05, 1.0, 0.38, k, pattern=PAT_VEHICLE)
        if ridden:
            self.cylinder(obj, -0.2, 0, 0.8, 1.65, 0.26, k, color=(0.12, 0.12, 0.14))
            self.ellipsoid(obj, -0.15, 0, 1.78, 0.16, 0.16, 0.16, k, color=(0.85, 0.85, 0.88))

    def bicycle(self, obj: int, ridden: bool) -> None:
        k = C["bicycle"]
        self.box(obj, 0, 0, 0.05, 0.95, 0.85, 0.09, k)
        self.box(obj, 0.55, 0, 0.95, 1.05, 0.06, 0.3, k, color=(0.15, 0.15, 0.15))
        if ridden:  # nuScenes counts the rider as part of the bicycle
            self.cylinder(obj, -0.15, 0, 0.75, 1.6, 0.22, k, color=(0.55, 0.75, 0.85))
            self.ellipsoid(obj, -0.05, 0, 1.72, 0.13, 0.13, 0.14, k, color=(0.9, 0.9, 0.3))

    def pedestrian(self, obj: int) -> None:
        r = self.rng
        k = C["pedestrian"]
        h = r.uniform(1.45, 1.8)
        rad = r.uniform(0.2, 0.27)
        col = CLASS_COLORS[k] if r.random() < 0.6 else r.uniform(0.1, 0.6, 3)
        self.cylinder(obj, 0, 0, 0.0, h, rad, k, color=col, jitter=0.25)
        self.ellipsoid(obj, 0, 0, h + 0.12, 0.11, 0.11, 0.13, k, color=(0.85, 0.66, 0.52), jitter=0.15)

    def cone(self, obj: int) -> None:
        self.cylinder(obj, 0, 0, 0.0, 0.72, 0.17, C["traffic_cone"], pattern=PAT_BAND, jitter=0.05)

    def barrier(self, obj: int, length: float = 2.0) -> None:
        self.box(obj, 0, 0, 0.0, 0.95, length / 2, 0.25, C["barrier"], pattern=PAT_STRIPES, jitter=0.06)

    def clutter(self, obj: int) -> None:
        """'others': bins, crates, electrical boxes; at most 0.27 m deep (the back strip)."""
        r = self.rng
        k = C["others"]
        choice = r.integers(3)
        if choice == 0:
            self.cylinder(obj, 0, 0, 0.0, r.uniform(0.9, 1.2), r.uniform(0.22, 0.27), k)
        elif choice == 1:
            self.box(obj, 0, 0, 0.0, r.uniform(0.5, 1.2), r.uniform(0.4, 0.8), r.uniform(0.2, 0.27), k)
        else:
            self.box(obj, 0, 0, 0.0, r.uniform(1.2, 1.7), 0.5, 0.25, k, color=(0.4, 0.42, 0.45))

    def pole(self, obj: int, lamp_side: float) -> None:
        r = self.rng
        k = C["manmade"]
        h = r.uniform(6.0, 9.0)
        grey = (0.42, 0.43, 0.45)
        self.cylinder(obj, 0, 0, 0.0, h, r.uniform(0.1, 0.15), k, color=grey)
        arm = r.uniform(1.2, 2.5)
        self.box(obj, 0, lamp_side * arm / 2, h - 0.15, h, 0.07, arm / 2, k, color=grey)
        self.box(obj, 0, lamp_side * arm, h - 0.3, h - 0.05, 0.25, 0.15, k, color=(0.9, 0.9, 0.8))

    def sign(self, obj: int) -> None:
        k = C["manmade"]
        self.cylinder(obj, 0, 0, 0.0, 2.8, 0.05, k, color=(0.5, 0.5, 0.52))
        self.box(
            obj,
            0,
            0,
            2.1,
            2.8,
            0.04,
            0.35,
            k,
            color=(0.15, 0.35, 0.75) if self.rng.random() < 0.5 else (0.85, 0.15, 0.1),
        )

    def tree(self, obj: int, scale: float = 1.0, street: bool = False) -> None:
        """A trunk and an ellipsoid crown; street trees are pruned high and narrow, so
        that their crowns clear the trucks of the outer lane."""
        r = self.rng
        k = C["vegetation"]
        trunk_h = r.uniform(2.6, 3.4) if street else r.uniform(1.8, 3.2) * scale
        self.cylinder(
            obj,
            0,
            0,
            0.0,
            trunk_h + 0.5,
            r.uniform(0.14, 0.22 if street else 0.28),
            k,
            color=(0.36, 0.25, 0.15),
            jitter=0.1,
        )
        rxy = r.uniform(1.0, 1.3) if street else r.uniform(1.4, 3.0) * scale
        rz = r.uniform(1.0, 1.5) if street else r.uniform(1.2, 2.6) * scale
        self.ellipsoid(
            obj, 0, 0, trunk_h + rz * 0.8, rxy, rxy * r.uniform(0.85, 1.0), rz, k, pattern=PAT_FOLIAGE, jitter=0.2
        )


def _make_road(rng: np.random.Generator, x_lo: float, x_hi: float, ego_x: float) -> Road:
    amps, freqs, phases = [], [], []
    if rng.random() < 0.8:  # curves: |f'| <= ~0.3, radii >= ~150 m
        for _ in range(2):
            wl = rng.uniform(250.0, 600.0)
            w = 2 * math.pi / wl
            amps.append(rng.uniform(0.0, 0.15) / w)
            freqs.append(w)
            phases.append(rng.uniform(0, 2 * math.pi))
    lanes = int(rng.choice([1, 2, 2, 3]))
    median = float(rng.uniform(1.5, 4.0)) if (lanes >= 2 and rng.random() < 0.4) else 0.0
    parking = tuple(float(rng.uniform(2.2, 2.7)) if rng.random() < 0.45 else 0.0 for _ in range(2))
    sidewalk = tuple(float(rng.uniform(3.0, 5.0)) for _ in range(2))
    # Cross streets: sometimes one right ahead of the ego, a few elsewhere.
    cross: list[float] = []
    if rng.random() < 0.5:
        cross.append(ego_x + rng.uniform(25.0, 60.0))
    for x in np.sort(rng.uniform(x_lo + 30, x_hi - 30, size=int(rng.integers(0, 3)))):
        if all(abs(x - c) > 60 for c in cross):
            cross.append(float(x))
    cross_half = tuple(float(rng.uniform(4.0, 7.0)) for _ in cross)
    road = Road(
        tuple(amps),
        tuple(freqs),
        tuple(phases),
        float(rng.uniform(3.2, 3.7)),
        lanes,
        median,
        parking,
        sidewalk,
        tuple(cross),
        cross_half,
    )
    # other_flat plazas (parking lots, squares); one near the ego start when nothing else
    # in the layout is other_flat, so every scene shows every ground class.
    plazas = []
    need = median == 0 and max(parking) == 0
    for i in range(int(rng.integers(0, 3)) + int(need)):
        x0 = ego_x + rng.uniform(-10.0, 20.0) if (i == 0 and need) else rng.uniform(x_lo, x_hi)
        x1 = x0 + rng.uniform(15.0, 40.0)
        if np.all(road.crossing_distance(np.linspace(x0, x1, 16)) > 3):
            plazas.append((float(x0), float(x1), int(rng.choice([-1, 1])), float(rng.uniform(10.0, 25.0))))
    return dataclasses.replace(road, plazas=tuple(plazas))


def _free_interval(blocked: list[tuple[float, float]], x0: float, x1: float) -> bool:
    return all(x1 <= b0 or x0 >= b1 for b0, b1 in blocked)


@dataclass
class _Layout:
    """What every section of a scene's generation shares: one random stream (the order of
    the sections is its contract: same seed, same scene), the road, the builder, the ego."""

    rng: np.random.Generator
    road: Road
    b: _Builder
    duration: float
    ego_x0: float
    ego_v: float
    ego_lane: int
    ego_d: float
    x_lo: float
    x_hi: float
    blocked: dict[int, list[tuple[float, float]]]
    ego_gap: float = EGO_GAP  # free road ahead of the ego in its lane, to the next vehicle's tail (m)


def make_scene(seed: int, num_frames: int = 120, ego_gap: tuple[float, float] | None = None) -> Scene:
    """Generate a street scene deterministically from `seed`, for `num_frames` 12 Hz frames.

    `ego_gap` (lo, hi): the free road ahead of the ego in its lane is drawn from it (m, to the
    tail of the next vehicle, which drives at the ego's speed); None keeps EGO_GAP. The draw
    has its own random stream, so the rest of the scene is that of the seed either way."""
    if num_frames < 1:
        raise ValueError("a scene needs at least one frame")
    lay = _layout(np.random.default_rng(seed), num_frames)
    if ego_gap is not None:
        lo, hi = (float(v) for v in ego_gap)
        if not 0.0 <= lo <= hi:
            raise ValueError(f"ego_gap must be 0 <= lo <= hi, got {ego_gap}")
        lay.ego_gap = float(np.random.default_rng([seed, 0x6E67]).uniform(lo, hi))
    _construction_site(lay)
    for side in (-1, 1):
        _buildings(lay, side)
        _street_furniture(lay, side)
    for side in (-1, 1):
        _parked_two_wheelers(lay, side)
    _traffic(lay)
    _parked_vehicles(lay)
    for side in (-1, 1):
        _pedestrians(lay, side)
    _cross_traffic(lay)
    return _assemble(lay, seed, num_frames)


def _layout(rng: np.random.Generator, num_frames: int) -> _Layout:
    """The ego's start and speed, the road, and the stretches no building may take."""
    duration = (num_frames - 1) / FRAME_RATE
    ego_x0 = float(rng.uniform(200.0, 2000.0))
    ego_v = 0.0 if rng.random() < 0.12 else float(rng.uniform(4.0, 12.0))
    ego_x1 = ego_x0 + ego_v * duration
    x_lo, x_hi = ego_x0 - CONTENT_MARGIN, ego_x1 + CONTENT_MARGIN
    road = _make_road(rng, x_lo, x_hi, ego_x0)
    ego_lane = int(rng.integers(road.lanes))
    blocked = {
        s: [(xc - hc - 6.0, xc + hc + 6.0) for xc, hc in zip(road.cross_x, road.cross_half, strict=True)]
        for s in (-1, 1)
    }
    for x0, x1, side, _ in road.plazas:
        blocked[side].append((x0 - 2.0, x1 + 2.0))
    b = _Builder(rng, road)
    return _Layout(rng, road, b, duration, ego_x0, ego_v, ego_lane, road.lane_center(ego_lane, -1), x_lo, x_hi, blocked)


def _construction_site(lay: _Layout) -> None:
    """A site behind one sidewalk near the ego start (cones, barriers, an excavator), where a
    building would otherwise stand."""
    rng, road, b, blocked, ego_x0 = lay.rng, lay.road, lay.b, lay.blocked, lay.ego_x0
    if rng.random() >= 0.9:
        return
    spots = [
        (float(x), int(sd)) for x in rng.permutation(np.arange(-30.0, 21.0, 5.0)) for sd in rng.permutation([-1, 1])
    ]
    free = [(x, sd) for x, sd in spots if _free_interval(blocked[sd], ego_x0 + x - 2, ego_x0 + x + 22)]
    if not free:
        return
    x0, side = ego_x0 + free[0][0], free[0][1]
    _, e1, e2 = road.edges(side)
    blocked[side].append((x0 - 2, x0 + 22))
    for xb in np.arange(x0, x0 + 20, 2.1):
        b.barrier(b.road_object(float(xb) + 1.0, side * (e2 + 0.4)))
    for xb in np.arange(x0, x0 + 20, 3.0):
        b.reserve(side, float(xb), e1 + 0.35, 0.3, 0.3)
        b.cone(b.road_object(float(xb), side * (e1 + 0.35)))
    o = b.road_object(x0 + rng.uniform(5, 14), side * (e2 + 4.0), yaw=float(rng.uniform(-1.5, 1.5)))
    b.construction_vehicle(o, rng.uniform(3.5, 4.5))


def _buildings(lay: _Layout, side: int) -> None:
    """Buildings (with walls or hedges in front) and trees on open ground along one side."""
    rng, road, b, blocked = lay.rng, lay.road, lay.b, lay.blocked
    _, e1, e2 = road.edges(side)
    setback = rng.uniform(0.8, 8.0)
    wall = rng.random() < 0.3
    x = lay.x_lo
    while x < lay.x_hi:
        width = rng.uniform(8.0, 24.0)
        gap = rng.uniform(0.0, 6.0) if rng.random() < 0.8 else rng.uniform(8.0, 20.0)
        if _free_interval(blocked[side], x, x + width):
            depth = rng.uniform(8.0, 18.0)
            height = rng.uniform(4.0, 22.0) if rng.random() < 0.85 else rng.uniform(22.0, 40.0)
            o = b.road_object(x + width / 2, side * (e2 + setback + depth / 2))
            col = np.clip(CLASS_COLORS[C["manmade"]] * rng.uniform(0.7, 1.15, 3), 0, 1)
            b.box(o, 0, 0, 0.0, height, width / 2, depth / 2, C["manmade"], color=col, pattern=PAT_FACADE)
            if setback > 2.0 and rng.random() < 0.5:
                ho = b.road_object(x + width / 2, side * (e2 + 0.9))
                if wall:
                    h = rng.uniform(1.0, 2.2)
                    b.box(ho, 0, 0, 0.0, h, width / 2 - 0.3, 0.2, C["manmade"], color=(0.62, 0.6, 0.57))
                else:
                    h = rng.uniform(0.7, 1.5)
                    b.box(ho, 0, 0, 0.0, h, width / 2 - 0.5, 0.5, C["vegetation"], pattern=PAT_FOLIAGE)
        elif rng.random() < 0.5:
            # open ground behind the sidewalk: a tree on the terrain, if there is room
            xt = x + rng.uniform(0.0, width)
            if _free_interval(blocked[side], xt - 3.5, xt + 3.5):
                b.tree(b.road_object(xt, side * (e2 + rng.uniform(3.5, 8.0))), rng.uniform(1.0, 1.4))
        x += width + gap


def _street_furniture(lay: _Layout, side: int) -> None:
    """Poles, street trees, signs and clutter in the kerb zone of one sidewalk."""
    rng, road, b = lay.rng, lay.road, lay.b
    _, e1, e2 = road.edges(side)
    trees = rng.random() < 0.6
    x = lay.x_lo + rng.uniform(0, 10)
    while x < lay.x_hi:
        step = rng.uniform(6.0, 14.0)
        if road.crossing_distance(np.array([x]))[0] > 1.5:
            u = rng.random()
            a = e1 + rng.uniform(0.35, 0.6)
            if u < 0.3 and b.reserve(side, x, a, 0.5, 0.3):
                b.pole(b.road_object(x, side * a), lamp_side=-float(side))
            elif 0.3 <= u < 0.55 and trees and b.reserve(side, x, e1 + 1.05, 0.5, 0.25):
                b.tree(b.road_object(x, side * (e1 + 1.05)), street=True)
            elif 0.55 <= u < 0.63 and b.reserve(side, x, a, 0.5, 0.3):
                b.sign(b.road_object(x, side * a))
            elif 0.63 <= u < 0.75 and b.reserve(side, x, e2 - 0.3, 0.9, 0.27):
                b.clutter(b.road_object(x, side * (e2 - 0.3), yaw=float(rng.uniform(-0.1, 0.1))))
        x += step


def _parked_two_wheelers(lay: _Layout, side: int) -> None:
    """Bicycles, a motorcycle and clutter near the ego start (always in view). Two-wheelers
    park along the kerb, turned at most ~15 degrees: they stay clear of the walking lanes."""
    rng, road, b, ego_x0 = lay.rng, lay.road, lay.b, lay.ego_x0
    _, e1, e2 = road.edges(side)
    x = ego_x0 + rng.uniform(-15.0, 25.0)
    for k in range(int(rng.integers(1, 4))):
        xk = x + 2.0 * k
        clear = road.crossing_distance(np.array([xk - 1, xk + 1])).min() > 1.5
        if clear and b.reserve(side, xk, e1 + 0.7, 0.95, 0.45):
            b.bicycle(b.road_object(xk, side * (e1 + 0.7), yaw=float(rng.uniform(-0.25, 0.25))), ridden=False)
    x = ego_x0 + rng.uniform(-20.0, 30.0)
    if road.crossing_distance(np.array([x - 1.2, x + 1.2])).min() > 1.5 and b.reserve(side, x, e1 + 0.7, 1.1, 0.55):
        b.motorcycle(b.road_object(x, side * (e1 + 0.7), yaw=float(rng.uniform(-0.25, 0.25))), ridden=False)
    for _ in range(int(rng.integers(1, 3))):
        x = ego_x0 + rng.uniform(-20.0, 35.0)
        if road.crossing_distance(np.array([x]))[0] > 1.5 and b.reserve(side, x, e2 - 0.3, 0.9, 0.27):
            b.clutter(b.road_object(x, side * (e2 - 0.3)))


_VEHICLE_LENGTHS = {
    "car": (4.0, 4.9),
    "truck": (6.5, 9.0),
    "semi": (13.0, 16.0),
    "bus": (10.0, 12.5),
    "motorcycle": (2.0, 2.0),
    "construction": (3.5, 4.5),
    "trailer": (7.0, 11.0),
}
_MOVING_KINDS = ["car", "truck", "semi", "bus", "motorcycle", "construction"]
_MOVING_P = [0.72, 0.09, 0.05, 0.06, 0.07, 0.01]


def _add_vehicle(b: _Builder, kind: str, o: int, length: float) -> None:
    if kind == "car":
        b.car(o, length)
    elif kind == "truck":
        b.truck(o, length)
    elif kind == "semi":
        b.truck(o, length, trailer=True)
    elif kind == "bus":
        b.bus(o, length)
    elif kind == "motorcycle":
        b.motorcycle(o, ridden=True)
    elif kind == "construction":
        b.construction_vehicle(o, length)
    elif kind == "trailer":
        b.trailer(o, length)


def _traffic(lay: _Layout) -> None:
    """Traffic in every lane: one speed per lane (no overtaking inside a lane, so no collisions)."""
    lanes = [(side, k) for side in (-1, 1) for k in range(lay.road.lanes)]
    featured = _featured_vehicles(lay, lanes)
    for side, k in lanes:
        _lane_traffic(lay, side, k, featured[(side, k)])


def _featured_vehicles(lay: _Layout, lanes: list[tuple[int, int]]) -> dict[tuple[int, int], list[tuple[float, str]]]:
    """A bus, a truck, a semi-trailer and a motorcycle near the ego start, spread over the
    lanes other than the ego's."""
    rng = lay.rng
    featured: dict[tuple[int, int], list[tuple[float, str]]] = {ln: [] for ln in lanes}
    others = [ln for ln in lanes if ln != (-1, lay.ego_lane)]
    for kind in ["bus", "truck", "semi", "motorcycle"]:
        if rng.random() < 0.9:
            fewest = min(len(featured[ln]) for ln in others)
            cands = [ln for ln in others if len(featured[ln]) == fewest]
            featured[cands[int(rng.integers(len(cands)))]].append((lay.ego_x0 + rng.uniform(-20.0, 30.0), kind))
    return featured


def _lane_traffic(lay: _Layout, side: int, k: int, featured: list[tuple[float, str]]) -> None:
    """One lane's vehicles from end to end of the scene, and cyclists on the outer lane."""
    rng, road, b, ego_x0, duration = lay.rng, lay.road, lay.b, lay.ego_x0, lay.duration
    is_ego = (side, k) == (-1, lay.ego_lane)
    # Cyclists ride at the outer edge of the outer lane; a lane with cyclists carries
    # no wide vehicles, which would not fit beside them.
    cyclists = k == road.lanes - 1 and not featured and rng.random() < 0.6
    v = lay.ego_v if is_ego else float(rng.uniform(3.0, 13.0)) * (0.0 if rng.random() < 0.1 else 1.0)
    vx = -v if side > 0 else v
    d = road.lane_center(k, side)
    span = abs(vx) * duration + 40.0
    pending = sorted(featured)
    cursor = lay.x_lo - (span if side < 0 else 0.0)  # the lane is free from here on (+x)
    end = lay.x_hi + (span if side > 0 else 0.0)
    while cursor < end:
        if pending and pending[0][0] - cursor < 40.0:
            fx, kind = pending.pop(0)
            length = float(rng.uniform(*_VEHICLE_LENGTHS[kind]))
            x = max(fx, cursor + length / 2)
        else:
            kind = str(rng.choice(_MOVING_KINDS, p=_MOVING_P))
            if cyclists and kind in ("truck", "semi", "bus", "construction"):
                kind = "car"
            length = float(rng.uniform(*_VEHICLE_LENGTHS[kind]))
            x = cursor + length / 2
        if is_ego and x - length / 2 < ego_x0 + lay.ego_gap and x + length / 2 > ego_x0 - 12.0:
            x = ego_x0 + lay.ego_gap + length / 2  # keep the ego's own gap free
        if not (vx == 0.0 and road.crossing_distance(np.array([x]))[0] < 2.0):  # stopped traffic keeps junctions clear
            _add_vehicle(b, kind, b.road_object(x, d, vx=vx, flip=side > 0), length)
        cursor = x + length / 2 + rng.uniform(6.0, 35.0)
    if cyclists:
        bvx = float(rng.uniform(3.0, 6.0)) * (-1 if side > 0 else 1)
        xb = ego_x0 + rng.uniform(-30.0, 40.0) - bvx * duration * 0.3
        for _ in range(int(rng.integers(1, 3))):
            b.bicycle(b.road_object(xb, side * (road.half_width - 0.4), vx=bvx, flip=side > 0), ridden=True)
            xb += rng.uniform(4.0, 15.0)


def _parked_vehicles(lay: _Layout) -> None:
    """Parked vehicles in the parking lanes, and rows of cars in the plazas."""
    rng, road, b = lay.rng, lay.road, lay.b
    for side in (-1, 1):
        pk = road.parking[0 if side < 0 else 1]
        if pk <= 0:
            continue
        d = side * (road.half_width + pk / 2)
        cursor = lay.x_lo
        while cursor < lay.x_hi:
            kind = str(rng.choice(["car", "truck", "trailer"], p=[0.84, 0.09, 0.07]))
            length = float(rng.uniform(*_VEHICLE_LENGTHS[kind]))
            x = cursor + length / 2
            if road.crossing_distance(np.array([x - length / 2, x + length / 2])).min() > 1.0 and rng.random() < 0.7:
                _add_vehicle(b, kind, b.road_object(x, d, flip=side > 0), length)
            cursor = x + length / 2 + rng.uniform(1.0, 12.0)
    for x0, x1, side, depth in road.plazas:
        _, _, e2 = road.edges(side)
        for xr in np.arange(x0 + 1.5, x1 - 1.5, 2.7):
            for row in range(int(depth // 6)):
                if rng.random() < 0.55:
                    length = float(rng.uniform(*_VEHICLE_LENGTHS["car"]))
                    b.car(b.road_object(float(xr), side * (e2 + 3.0 + 6.0 * row), yaw=math.pi / 2), length)


def _pedestrians(lay: _Layout, side: int) -> None:
    """Walkers in two slots of one sidewalk (one speed per slot), and people standing."""
    rng, road, b, duration = lay.rng, lay.road, lay.b, lay.duration
    _, e1, e2 = road.edges(side)
    for slot, sign in zip(WALK_LANES, (1.0, -1.0), strict=True):
        v = float(rng.uniform(0.8, 1.6)) * sign
        x = lay.x_lo - abs(v) * duration
        while x < lay.x_hi + abs(v) * duration:
            x += rng.uniform(3.0, 25.0)
            b.pedestrian(b.road_object(x, side * (e1 + slot), vx=v, flip=sign < 0))
    for _ in range(int(rng.integers(2, 6))):
        x = lay.ego_x0 + rng.uniform(-25.0, 40.0)
        if b.reserve(side, x, e2 - 0.3, 0.3, 0.27):
            b.pedestrian(b.road_object(x, side * (e2 - 0.3)))


def _cross_traffic(lay: _Layout) -> None:
    """Cars waiting on the cross streets before each junction."""
    rng, road, b = lay.rng, lay.road, lay.b
    for xc, hc in zip(road.cross_x, road.cross_half, strict=True):
        for side in (-1, 1):
            _, _, e2 = road.edges(side)
            yc = float(road.center_y(xc))
            lane_off = -hc / 2 if side > 0 else hc / 2  # right-hand traffic heading to the main road
            y = yc + side * (e2 + 4.0)
            for _ in range(int(rng.integers(0, 4))):
                length = float(rng.uniform(*_VEHICLE_LENGTHS["car"]))
                y += side * length / 2
                b.car(b.static_object(xc + lane_off, y, -side * math.pi / 2), length)
                y += side * (length / 2 + rng.uniform(1.5, 4.0))


def _assemble(lay: _Layout, seed: int, num_frames: int) -> Scene:
    b = lay.b
    parts = list(zip(*b.parts, strict=True))
    prims = Primitives(
        kind=np.array(parts[1], dtype=np.int8),
        center=np.array(parts[2], dtype=np.float64),
        half=np.array(parts[3], dtype=np.float64),
        yaw=np.array(parts[4], dtype=np.float64),
        cls=np.array(parts[5], dtype=np.uint8),
        color=np.array(parts[6], dtype=np.float32),
        pattern=np.array(parts[7], dtype=np.int8),
        seed=np.array(parts[8], dtype=np.uint32),
    )
    return Scene(
        seed=seed,
        road=lay.road,
        num_frames=num_frames,
        parts=prims,
        part_object=np.array(parts[0], dtype=np.int64),
        obj_pose=np.array(b.static, dtype=np.float64).reshape(-1, 3),
        obj_track=np.array(b.track, dtype=np.float64).reshape(-1, 4),
        obj_moving=np.array(b.moving, dtype=bool),
        ego_track=(lay.ego_x0, lay.ego_d, lay.ego_v),
        info={"ego_lane": lay.ego_lane, "ego_speed": lay.ego_v},
    )


# --------------------------------------------------------------------------- voxelisation


def voxelize(
    prims: Primitives, road: Road, ego2global: np.ndarray, grid: VoxelGrid, sub: int = 2, grow: float = VOXEL_GROW
) -> np.ndarray:
    """Occ3D semantics (X, Y, Z) uint8 of primitives given in the ego frame.

    Each voxel is sampled at sub^3 points. The ground fills the samples below z = 0 of the
    one voxel layer that contains z = 0 (Occ3D: [-0.2, 0.2)), with the class of the ground
    at each sample; below that layer everything stays free, as in Occ3D, where no sensor
    sees under the road. Objects fill the samples (z >= 0) inside them.

    A voxel takes the most frequent class of its non-free samples, an object winning a tie
    with the ground (so a pedestrian's feet keep their voxel). A voxel with no sample inside
    anything is still occupied when a sample lies inside a primitive grown by `grow`: then
    every voxel that a surface passes through is occupied, as in Occ3D, where any voxel with
    a lidar return is, and thin parts (poles, bicycle frames) cannot slip between samples.
    """
    vs, ds = grid.voxel_size, grid.voxel_size / sub
    nx, ny, nz = (n * sub for n in grid.dims)
    lo = np.asarray(grid.lo, np.float64)
    axes = [lo[a] + (np.arange(n) + 0.5) * ds for a, n in enumerate((nx, ny, nz))]
    exact = np.full((nx, ny, nz), FREE, dtype=np.uint8)

    kz0 = int(math.floor((0.0 - lo[2]) / vs))
    ground_k = [k for k in range(kz0 * sub, (kz0 + 1) * sub) if axes[2][k] < 0.0]
    if ground_k:
        gx, gy = np.meshgrid(axes[0], axes[1], indexing="ij")
        wx = ego2global[0, 0] * gx + ego2global[0, 1] * gy + ego2global[0, 3]
        wy = ego2global[1, 0] * gx + ego2global[1, 1] * gy + ego2global[1, 3]
        gcls, _ = road.ground_class(wx, wy)
        exact[:, :, ground_k] = gcls[..., None]
    grown = exact.copy()
    k_obj = int(np.searchsorted(axes[2], 0.0))  # first sample layer at z >= 0

    half = prims.half
    big = half + grow
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    ext = np.stack(
        [np.abs(c) * big[:, 0] + np.abs(s) * big[:, 1], np.abs(s) * big[:, 0] + np.abs(c) * big[:, 1], big[:, 2]], 1
    )
    i0 = np.ceil((prims.center - ext - lo) / ds - 0.5).astype(np.int64)
    i1 = np.floor((prims.center + ext - lo) / ds - 0.5).astype(np.int64) + 1
    i0 = np.maximum(i0, [0, 0, k_obj])
    i1 = np.minimum(i1, [nx, ny, nz])
    for p in np.flatnonzero(np.all(i1 > i0, axis=1)):
        (a0, b0, c0), (a1, b1, c1) = i0[p], i1[p]
        bx = axes[0][a0:a1, None] - prims.center[p, 0]
        by = axes[1][None, b0:b1] - prims.center[p, 1]
        lx, ly = c[p] * bx + s[p] * by, -s[p] * bx + c[p] * by
        lz = axes[2][c0:c1] - prims.center[p, 2]
        for h, labels in ((big[p], grown), (half[p], exact)):
            u, v, w = lx / h[0], ly / h[1], lz / h[2]
            kind = prims.kind[p]
            if kind == KIND_BOX:
                inside = ((np.abs(u) <= 1) & (np.abs(v) <= 1))[..., None] & (np.abs(w) <= 1)
            elif kind == KIND_CYLINDER:
                inside = (u * u + v * v <= 1)[..., None] & (np.abs(w) <= 1)
            else:
                inside = (u * u + v * v)[..., None] + w * w <= 1
            labels[a0:a1, b0:b1, c0:c1][inside] = prims.cls[p]

    return _majority(exact, grown, grid.dims, sub)


_IS_OBJECT = np.array([i not in GROUND_CLASSES for i in range(FREE)], dtype=np.int64)


def _majority(exact: np.ndarray, grown: np.ndarray, dims: tuple[int, int, int], sub: int) -> np.ndarray:
    x, y, z = dims

    def per_voxel(labels: np.ndarray) -> np.ndarray:
        return labels.reshape(x, sub, y, sub, z, sub).transpose(0, 2, 4, 1, 3, 5).reshape(x * y * z, sub**3)

    g = per_voxel(grown)
    occupied = np.flatnonzero((g != FREE).any(axis=1))  # grown covers exact
    e = per_voxel(exact)[occupied]
    use_grown = (e == FREE).all(axis=1)
    sel = np.where(use_grown[:, None], g[occupied], e)
    counts = (sel[:, :, None] == np.arange(FREE, dtype=np.uint8)).sum(axis=1)
    score = 2 * counts + (counts > 0) * _IS_OBJECT
    out = np.full(x * y * z, FREE, dtype=np.uint8)
    out[occupied] = np.argmax(score, axis=1).astype(np.uint8)
    return out.reshape(x, y, z)
