"""Procedural driving worlds: roads, sidewalks with curbs, terrain, buildings, vegetation, street
furniture and objects of every Occ3D class, with moving objects and an ego trajectory.

Everything is in a global frame (x east, y north, z up; metres) with the ground plane at z = 0.
A world is a list of primitives (oriented boxes and axis-aligned ellipsoids), a BEV raster of the
flat classes, and trajectories. Deterministic for a given seed (numpy Generator).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from radocc.classes import OCC3D_CLASSES

C = {name: i for i, name in enumerate(OCC3D_CLASSES)}
THINGS = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
          "traffic_cone", "trailer", "truck")

# Base albedo per class (RGB in [0, 1]); instances vary around it.
ALBEDO = {
    "others": (0.55, 0.45, 0.35), "barrier": (0.85, 0.85, 0.80), "bicycle": (0.15, 0.35, 0.70),
    "bus": (0.85, 0.75, 0.20), "car": (0.50, 0.50, 0.55), "construction_vehicle": (0.95, 0.65, 0.10),
    "motorcycle": (0.20, 0.20, 0.22), "pedestrian": (0.45, 0.30, 0.25), "traffic_cone": (0.95, 0.40, 0.05),
    "trailer": (0.70, 0.70, 0.72), "truck": (0.75, 0.20, 0.15), "driveable_surface": (0.28, 0.28, 0.30),
    "other_flat": (0.45, 0.42, 0.38), "sidewalk": (0.62, 0.60, 0.57), "terrain": (0.35, 0.48, 0.22),
    "manmade": (0.68, 0.62, 0.55), "vegetation": (0.16, 0.42, 0.14),
}
# (length, width, height) ranges in metres for objects
SIZES = {
    "car": ((3.9, 4.9), (1.7, 2.0), (1.4, 1.8)), "truck": ((6.0, 9.0), (2.3, 2.6), (2.8, 3.6)),
    "bus": ((10.0, 12.5), (2.5, 2.7), (3.0, 3.5)), "trailer": ((6.0, 10.0), (2.3, 2.6), (2.6, 3.4)),
    "construction_vehicle": ((5.0, 7.0), (2.4, 2.8), (2.8, 3.6)), "motorcycle": ((1.8, 2.2), (0.7, 0.9), (1.2, 1.5)),
    "bicycle": ((1.6, 1.9), (0.5, 0.7), (1.0, 1.3)), "pedestrian": ((0.5, 0.8), (0.5, 0.8), (1.55, 1.9)),
    "others": ((0.6, 1.6), (0.5, 1.2), (0.5, 1.2)), "barrier": ((1.5, 2.5), (0.4, 0.6), (0.8, 1.1)),
    "traffic_cone": ((0.35, 0.5), (0.35, 0.5), (0.6, 0.9)),
}


@dataclass
class Primitive:
    """A solid: ``kind`` "box" (centre, size (l, w, h), yaw) or "ellipsoid" (centre, radii)."""

    kind: str
    cls: int
    instance: int
    center: np.ndarray
    size: np.ndarray
    yaw: float = 0.0
    albedo: tuple[float, float, float] = (0.5, 0.5, 0.5)


@dataclass
class Mover:
    """An object that moves: a primitive index and a polyline path it follows at ``speed`` m/s."""

    prim: int
    start: np.ndarray
    direction: np.ndarray
    speed: float


@dataclass
class World:
    """A static world plus movers and the ego path."""

    prims: list[Primitive]
    raster: np.ndarray  # (NX, NY) uint8 flat class of the ground at z = 0
    raster_origin: np.ndarray  # (x, y) of raster cell (0, 0)'s corner
    raster_res: float
    movers: list[Mover]
    ego_start: np.ndarray
    ego_direction: np.ndarray
    ego_speed: float
    things: list[int] = field(default_factory=list)  # primitive indices annotated with boxes

    def ground_class(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor((xy - self.raster_origin) / self.raster_res).astype(int)
        ij[:, 0] = ij[:, 0].clip(0, self.raster.shape[0] - 1)
        ij[:, 1] = ij[:, 1].clip(0, self.raster.shape[1] - 1)
        return self.raster[ij[:, 0], ij[:, 1]]

    def at_time(self, t: float) -> list[Primitive]:
        """Primitives with movers advanced to time ``t`` seconds."""
        prims = list(self.prims)
        for m in self.movers:
            p = prims[m.prim]
            c = p.center.copy()
            c[:2] = m.start[:2] + m.direction[:2] * m.speed * t
            prims[m.prim] = Primitive(p.kind, p.cls, p.instance, c, p.size, p.yaw, p.albedo)
        return prims

    def ego_pose(self, t: float) -> tuple[np.ndarray, float]:
        """Ego position (x, y) and yaw at time t."""
        pos = self.ego_start + self.ego_direction * self.ego_speed * t
        return pos, math.atan2(self.ego_direction[1], self.ego_direction[0])


def _albedo(rng, cls_name):
    """Instance colour: vehicles in many paint colours; everything else near its class colour."""
    base = np.array(ALBEDO[cls_name])
    if cls_name in ("car", "truck", "bus", "motorcycle", "bicycle", "trailer") and rng.random() < 0.6:
        base = rng.uniform(0.08, 0.95, 3)
    tint = rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, 3)
    return tuple(np.clip(base * tint, 0.02, 1.0))


def generate_world(rng: np.random.Generator, half_extent: float = 70.0, raster_res: float = 0.2,
                   duration: float = 5.0) -> World:
    """One procedural scene around a main road along x through the origin."""
    prims: list[Primitive] = []
    things: list[int] = []
    movers: list[Mover] = []
    inst = [0]

    def add(kind, cls_name, center, size, yaw=0.0, thing=False):
        inst[0] += 1
        prims.append(Primitive(kind, C[cls_name], inst[0], np.asarray(center, float), np.asarray(size, float), yaw,
                               _albedo(rng, cls_name)))
        if thing:
            things.append(len(prims) - 1)
        return len(prims) - 1

    n = int(round(2 * half_extent / raster_res))
    origin = np.array([-half_extent, -half_extent])
    xs = origin[0] + raster_res * (np.arange(n) + 0.5)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    raster = np.full((n, n), C["terrain"], np.uint8)

    road_w = rng.uniform(7.0, 11.0)
    walk_w = rng.uniform(2.0, 4.0)
    cross_x = [float(x) for x in rng.uniform(-45, 45, rng.integers(1, 3))]
    cross_w = [rng.uniform(6.0, 9.0) for _ in cross_x]
    # other_flat: parking areas / medians
    for _ in range(rng.integers(1, 4)):
        cx, cy = rng.uniform(-55, 55), rng.choice([-1, 1]) * rng.uniform(road_w / 2 + walk_w + 1, 25)
        sx, sy = rng.uniform(6, 20), rng.uniform(4, 10)
        raster[(abs(X - cx) < sx / 2) & (abs(Y - cy) < sy / 2)] = C["other_flat"]
    # sidewalks (raised 0.15 m: boxes) along the main road and the cross roads, then roads on top
    curb = 0.15
    for side in (-1, 1):
        yc = side * (road_w / 2 + walk_w / 2)
        add("box", "sidewalk", (0.0, yc, curb / 2), (2 * half_extent, walk_w, curb))
    for x0, w in zip(cross_x, cross_w):
        for side in (-1, 1):
            add("box", "sidewalk", (x0 + side * (w / 2 + walk_w / 2), 0.0, curb / 2), (walk_w, 2 * half_extent, curb))
    road = abs(Y) < road_w / 2
    for x0, w in zip(cross_x, cross_w):
        road |= abs(X - x0) < w / 2
    raster[road] = C["driveable_surface"]
    sidewalk_boxes = list(range(len(prims)))
    # carve sidewalks where roads cross them: split boxes is complex; instead lower crossings by
    # removing sidewalk where a road runs (sidewalk boxes are cut into pieces around crossings)
    pieces = []
    for i in sidewalk_boxes:
        p = prims[i]
        along_x = p.size[0] > p.size[1]
        lo = (p.center[0] if along_x else p.center[1]) - (p.size[0] if along_x else p.size[1]) / 2
        hi = lo + (p.size[0] if along_x else p.size[1])
        cuts = []
        if along_x:
            cuts = [(x0 - w / 2, x0 + w / 2) for x0, w in zip(cross_x, cross_w)]
        else:
            cuts = [(-road_w / 2, road_w / 2)]
        segs = [(lo, hi)]
        for a, b in cuts:
            segs = [s for seg in segs for s in ((seg[0], min(seg[1], a)), (max(seg[0], b), seg[1])) if s[1] - s[0] > 0.1]
        for a, b in segs:
            c = p.center.copy()
            sz = p.size.copy()
            if along_x:
                c[0], sz[0] = (a + b) / 2, b - a
            else:
                c[1], sz[1] = (a + b) / 2, b - a
            pieces.append(Primitive("box", p.cls, p.instance, c, sz, 0.0, p.albedo))
    prims[: len(sidewalk_boxes)] = []
    prims[0:0] = pieces
    for p in pieces:  # the ground under a sidewalk is sidewalk too
        raster[(abs(X - p.center[0]) < p.size[0] / 2) & (abs(Y - p.center[1]) < p.size[1] / 2)] = C["sidewalk"]
    off = len(pieces) - len(sidewalk_boxes)
    things = [t + off for t in things]

    def free_spot(cx, cy, r):
        for p in prims:
            if p.cls in (C["sidewalk"],):
                continue
            if np.hypot(p.center[0] - cx, p.center[1] - cy) < r + 0.5 * max(p.size[0], p.size[1]):
                return False
        return True

    edge = road_w / 2 + walk_w
    # buildings and walls beyond the sidewalks
    for side in (-1, 1):
        x = -half_extent
        while x < half_extent:
            length = rng.uniform(8, 25)
            if any(abs(x + length / 2 - x0) < w / 2 + walk_w + length / 2 for x0, w in zip(cross_x, cross_w)):
                x += length
                continue
            depth, height = rng.uniform(8, 16), rng.uniform(4, 16)
            setback = rng.uniform(1.0, 8.0)
            if rng.random() < 0.8:
                add("box", "manmade", (x + length / 2, side * (edge + setback + depth / 2), height / 2), (length, depth, height))
            elif rng.random() < 0.5:
                add("box", "manmade", (x + length / 2, side * (edge + setback), 1.0), (length, 0.3, 2.0))  # wall
            x += length + rng.uniform(1, 6)
    # trees (trunk + crown) and bushes on the terrain strips / sidewalk edges
    for _ in range(rng.integers(15, 30)):
        side = rng.choice([-1, 1])
        x, y = rng.uniform(-half_extent, half_extent), side * (edge + rng.uniform(-walk_w * 0.4, 1.0))
        if not free_spot(x, y, 1.5) or road[min(n - 1, int((x - origin[0]) / raster_res)), min(n - 1, int((y - origin[1]) / raster_res))]:
            continue
        h = rng.uniform(3, 8)
        add("box", "vegetation", (x, y, h * 0.3), (0.3, 0.3, h * 0.6))
        r = rng.uniform(1.2, 2.8)
        add("ellipsoid", "vegetation", (x, y, h * 0.6 + r * 0.6), (r, r, r * 0.8))
    for _ in range(rng.integers(5, 15)):
        side = rng.choice([-1, 1])
        x, y = rng.uniform(-half_extent, half_extent), side * (edge + rng.uniform(0.5, 4.0))
        if free_spot(x, y, 1.0):
            r = rng.uniform(0.6, 1.5)
            add("ellipsoid", "vegetation", (x, y, r * 0.5), (r, r * rng.uniform(0.7, 1.3), r * 0.7))
    # poles on the sidewalks
    for _ in range(rng.integers(6, 14)):
        side = rng.choice([-1, 1])
        x, y = rng.uniform(-half_extent, half_extent), side * (road_w / 2 + 0.4)
        if free_spot(x, y, 0.5):
            h = rng.uniform(3.0, 7.0)
            add("box", "manmade", (x, y, curb + h / 2), (0.25, 0.25, h))

    def size_of(name):
        return np.array([rng.uniform(*r) for r in SIZES[name]])

    lanes = [-road_w / 4, road_w / 4]
    # vehicles: one of every vehicle class, then more cars and random extras; parked along the road
    # edge or driving in a lane, mostly near the stretch the ego drives (x in [-30, 50])
    wanted = ["car"] * 4 + ["truck", "bus", "trailer", "construction_vehicle", "motorcycle", "bicycle"]
    extras = ["car"] * 6 + ["truck", "bus", "trailer", "construction_vehicle", "motorcycle", "bicycle"]
    wanted += [extras[rng.integers(len(extras))] for _ in range(rng.integers(6, 14))]
    for name in wanted:
        l, w, h = size_of(name)
        for _attempt in range(8):
            moving = rng.random() < 0.5 and name != "trailer"
            lane = rng.integers(2)
            y = lanes[lane] if moving else (1 if lane else -1) * (road_w / 2 - w / 2 - 0.2)
            x = rng.uniform(-35.0, 55.0) if rng.random() < 0.8 else rng.uniform(-half_extent + 8, half_extent - 8)
            if free_spot(x, y, l / 2 + 1.0):
                break
        else:
            continue
        yaw = (0.0 if lane == 1 else math.pi) + rng.normal(0, 0.03)
        i = add("box", name, (x, y, h / 2), (l, w, h), yaw, thing=True)
        if moving:
            spd = rng.uniform(1.5, 4.0) if name == "bicycle" else rng.uniform(2.0, 8.0)
            movers.append(Mover(i, np.array([x, y]), np.array([math.cos(yaw), math.sin(yaw)]), spd))
    # pedestrians on the sidewalks, some walking
    for _ in range(rng.integers(6, 16)):
        side = rng.choice([-1, 1])
        x, y = rng.uniform(-half_extent + 5, half_extent - 5), side * (road_w / 2 + rng.uniform(0.5, walk_w - 0.3))
        l, w, h = size_of("pedestrian")
        if not free_spot(x, y, 0.6):
            continue
        yaw = rng.uniform(-math.pi, math.pi)
        i = add("box", "pedestrian", (x, y, curb + h / 2), (l, w, h), yaw, thing=True)
        if rng.random() < 0.6:
            d = rng.choice([-1.0, 1.0])
            prims[i].yaw = 0.0 if d > 0 else math.pi
            movers.append(Mover(i, np.array([x, y]), np.array([d, 0.0]), rng.uniform(0.8, 1.6)))
    # barriers and cones at a work zone by the road edge; others (debris, pushables)
    for _ in range(rng.integers(1, 3)):
        x0, side = rng.uniform(-25, 45), rng.choice([-1, 1])
        for k in range(rng.integers(3, 7)):
            l, w, h = size_of("barrier")
            x, y = x0 + k * (l + 0.3), side * (road_w / 2 - 0.35)
            if free_spot(x, y, l / 2):
                add("box", "barrier", (x, y, h / 2), (l, w, h), 0.0, thing=True)
        for k in range(rng.integers(2, 6)):
            l, w, h = size_of("traffic_cone")
            x, y = x0 + rng.uniform(-6, 6), side * (road_w / 2 - rng.uniform(0.8, 1.4))
            if free_spot(x, y, 0.4):
                add("box", "traffic_cone", (x, y, h / 2), (l, w, h), 0.0, thing=True)
    for _ in range(rng.integers(2, 6)):
        side = rng.choice([-1, 1])
        x, y = rng.uniform(-half_extent, half_extent), side * (road_w / 2 + rng.uniform(0.3, walk_w))
        l, w, h = size_of("others")
        if free_spot(x, y, 0.8):
            add("box", "others", (x, y, curb + h / 2), (l, w, h), rng.uniform(-math.pi, math.pi), thing=True)

    # the ego drives in the right-hand lane, along +x, through the scene
    ego_speed = rng.uniform(3.0, 7.0)
    ego_start = np.array([rng.uniform(-20.0, -10.0), lanes[1]])
    # keep the ego's lane clear along the stretch it drives (parked and moving things alike)
    x_end = ego_start[0] + ego_speed * duration + 15.0
    keep = [i for i, p in enumerate(prims)
            if not (i in things and abs(p.center[1] - ego_start[1]) < 1.4 + p.size[1] / 2 and ego_start[0] - 6 < p.center[0] < x_end)]
    remap = {old: new for new, old in enumerate(keep)}
    prims = [prims[i] for i in keep]
    things = [remap[i] for i in things if i in remap]
    movers = [Mover(remap[m.prim], m.start, m.direction, m.speed) for m in movers if m.prim in remap]
    return World(prims, raster, origin, raster_res, movers, ego_start, np.array([1.0, 0.0]), ego_speed, things)
