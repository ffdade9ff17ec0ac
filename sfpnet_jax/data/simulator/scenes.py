"""Procedural scene layouts: a street and an industrial (substation-like) yard.

World frame: z up, ground z = 0, the main road runs along x, the sensor
drives along +x at ``y = ego_y``. Objects are analytic primitives (see
geometry.py), labelled with raw ids from :data:`RAW` (SemanticKITTI raw ids,
so a synthetic root also reads through the SemanticKITTI table).
"""

from __future__ import annotations

import numpy as np

from .geometry import Scene, SceneBuilder

# raw ids (SemanticKITTI numbering) of what the simulator draws
RAW = {
    "unlabeled": 0,
    "car": 10,
    "truck": 18,
    "person": 30,
    "road": 40,
    "sidewalk": 48,
    "building": 50,
    "fence": 51,
    "lane-marking": 60,
    "vegetation": 70,
    "trunk": 71,
    "terrain": 72,
    "pole": 80,
    "traffic-sign": 81,
}

# base reflectivity per raw class (intensity model: refl * incidence term)
REFLECTIVITY = {
    "road": 0.22, "lane-marking": 0.75, "sidewalk": 0.35, "terrain": 0.45, "building": 0.32,
    "vegetation": 0.5, "trunk": 0.35, "car": 0.25, "truck": 0.3, "person": 0.3, "pole": 0.4,
    "traffic-sign": 0.95, "fence": 0.38,
}

SCENES = ("street", "industrial")


class _Ids:
    def __init__(self):
        self.n = 0

    def __call__(self):
        self.n += 1
        return self.n


def _refl(rng, cls):
    return float(np.clip(REFLECTIVITY[cls] * rng.uniform(0.8, 1.2), 0.02, 1.0))


def _car(b, rng, x, y, yaw, inst):
    L, W = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9)
    z_body = rng.uniform(0.95, 1.1)
    refl = _refl(rng, "car")
    b.box_on_ground(x, y, 0.18, z_body, L, W, yaw, RAW["car"], inst, refl)
    cl = L * rng.uniform(0.45, 0.6)
    off = -0.08 * L
    b.box_on_ground(x + off * np.cos(yaw), y + off * np.sin(yaw), z_body, rng.uniform(1.35, 1.6),
                    cl, W * 0.88, yaw, RAW["car"], inst, refl)
    return L


def _truck(b, rng, x, y, yaw, inst):
    Lc, W = rng.uniform(5.0, 9.0), rng.uniform(2.3, 2.5)
    H = rng.uniform(3.2, 3.9)
    refl = _refl(rng, "truck")
    c, s = np.cos(yaw), np.sin(yaw)
    # cargo box, chassis, cab (cab in front along yaw)
    b.box_on_ground(x, y, 1.0, H, Lc, W, yaw, RAW["truck"], inst, refl)
    b.box_on_ground(x, y, 0.35, 1.0, Lc, W * 0.8, yaw, RAW["truck"], inst, refl)
    off = Lc / 2 + 1.1
    b.box_on_ground(x + off * c, y + off * s, 0.35, rng.uniform(2.6, 3.1), 2.2, W, yaw, RAW["truck"], inst, refl)
    return Lc + 2.2


def _pedestrian(b, rng, x, y, inst):
    r = rng.uniform(0.17, 0.24)
    h = rng.uniform(1.3, 1.55)
    refl = _refl(rng, "person")
    b.cylinder(x, y, 0.0, h, r, RAW["person"], inst, refl)
    b.ellipsoid((x, y, h + 0.12), (0.1, 0.1, 0.12), RAW["person"], inst, refl)


def _tree(b, rng, x, y, inst):
    tr = rng.uniform(0.12, 0.3)
    th = rng.uniform(1.8, 3.5)
    b.cylinder(x, y, 0.0, th + 0.5, tr, RAW["trunk"], 0, _refl(rng, "trunk"))
    rxy = rng.uniform(1.5, 3.5)
    rz = rng.uniform(1.4, 3.0)
    b.ellipsoid((x, y, th + rz * 0.8), (rxy * rng.uniform(0.85, 1.15), rxy, rz), RAW["vegetation"], 0,
                _refl(rng, "vegetation"))


def _sign(b, rng, x, y, facing_yaw):
    h = rng.uniform(2.0, 2.8)
    b.cylinder(x, y, 0.0, h, 0.035, RAW["pole"], 0, _refl(rng, "pole"))
    w, hh = rng.uniform(0.55, 0.9), rng.uniform(0.55, 0.9)
    # thin plate at the top, facing along facing_yaw
    b.box((x, y, h + hh / 2 - 0.05), (0.04, w, hh), facing_yaw, RAW["traffic-sign"], 0, _refl(rng, "traffic-sign"))


def street_scene(rng: np.random.Generator, extent: float = 110.0, ego_path: float = 12.0):
    """A straight street with an optional cross street.

    Returns (scene, ego_y, sensor_yaw_offset).
    """
    b = SceneBuilder()
    new_id = _Ids()
    rw = rng.uniform(3.5, 7.5)  # road half width
    cross = rng.random() < 0.5
    xc, rw2 = (rng.uniform(-45, 45), rng.uniform(3.5, 6.5)) if cross else (1e9, 0.0)
    side_w = {s: rng.uniform(1.8, 4.0) for s in (-1, 1)}
    terr_w = {s: rng.uniform(0.5, 10.0) for s in (-1, 1)}
    sw2 = rng.uniform(1.8, 3.5)

    def in_cross(x, margin=0.0):
        return abs(x - xc) < rw2 + sw2 + margin

    # ground: road, lane markings, sidewalks (rest: terrain)
    E = extent + 200
    refl_road = _refl(rng, "road")
    for s in (-1, 1):
        y0, y1 = sorted((s * rw, s * (rw + side_w[s])))
        b.ground_rect(-E, E, y0, y1, RAW["sidewalk"], _refl(rng, "sidewalk"))
    if cross:
        b.ground_rect(xc - rw2 - sw2, xc + rw2 + sw2, -E, E, RAW["sidewalk"], _refl(rng, "sidewalk"))
        b.ground_rect(xc - rw2, xc + rw2, -E, E, RAW["road"], refl_road)
    b.ground_rect(-E, E, -rw, rw, RAW["road"], refl_road)
    # dashed centre line + edge lines
    dash, gap = 3.0, rng.uniform(3.0, 9.0)
    x = -extent
    while x < extent:
        if not in_cross(x) and not in_cross(x + dash):
            b.ground_rect(x, x + dash, -0.07, 0.07, RAW["lane-marking"], _refl(rng, "lane-marking"))
        x += dash + gap
    for s in (-1, 1):
        y = s * (rw - 0.3)
        b.ground_rect(-E, E, y - 0.06, y + 0.06, RAW["lane-marking"], _refl(rng, "lane-marking"))

    ego_y = -rng.uniform(0.15, 0.45) * rw
    ego_y = max(ego_y, -rw + 2.2)

    # buildings along both sides
    for s in (-1, 1):
        face = rw + side_w[s] + terr_w[s]
        x = -extent + rng.uniform(0, 10)
        while x < extent:
            gap = rng.uniform(0.0, 6.0) if rng.random() < 0.6 else rng.uniform(5.0, 18.0)
            L = rng.uniform(8.0, 30.0)
            x0, x1 = x + gap, x + gap + L
            x = x1
            if cross and not (x1 < xc - rw2 - sw2 - 1 or x0 > xc + rw2 + sw2 + 1):
                continue
            if gap > 5.0 and rng.random() < 0.6:  # trees / hedges in the gap between buildings
                for _ in range(rng.integers(1, 4)):
                    _tree(b, rng, x0 - gap * rng.uniform(0.2, 0.8), s * (face + rng.uniform(1.0, 8.0)), 0)
            depth = rng.uniform(8.0, 20.0)
            H = rng.uniform(4.0, 25.0) if rng.random() < 0.9 else rng.uniform(25.0, 40.0)
            fy = face + rng.uniform(0.0, 2.0)
            yaw = rng.normal(0.0, np.deg2rad(1.5))
            b.box_on_ground((x0 + x1) / 2, s * (fy + depth / 2), 0.0, H, L, depth, yaw, RAW["building"], 0,
                            _refl(rng, "building"))
            if rng.random() < 0.3:  # a lower annex / shop front
                ad = rng.uniform(1.0, 3.0)
                b.box_on_ground((x0 + x1) / 2, s * (fy - ad / 2 + 0.01), 0.0, rng.uniform(2.8, 4.5),
                                L * rng.uniform(0.3, 0.9), ad, yaw, RAW["building"], 0, _refl(rng, "building"))
        # fences along the terrain strip
        if rng.random() < 0.6:
            x = -extent
            while x < extent:
                L = rng.uniform(10.0, 40.0)
                x0 = x + rng.uniform(5.0, 30.0)
                x = x0 + L
                if cross and in_cross(x0, 2) or cross and in_cross(x0 + L, 2):
                    continue
                fy = s * (face - rng.uniform(0.2, 1.0))
                b.box_on_ground(x0 + L / 2, fy, 0.0, rng.uniform(0.9, 2.0), L, rng.uniform(0.04, 0.1), 0.0,
                                RAW["fence"], 0, _refl(rng, "fence"))
        # trees along the sidewalk or in the terrain strip
        if rng.random() < 0.85:
            x = -extent + rng.uniform(0, 10)
            in_terrain = terr_w[s] > 3.0 and rng.random() < 0.5
            spacing = rng.uniform(5.0, 12.0)
            while x < extent:
                x += spacing * rng.uniform(0.7, 1.3)
                if cross and in_cross(x, 2):
                    continue
                y = s * (face - terr_w[s] / 2) if in_terrain else s * (rw + side_w[s] - 0.5)
                _tree(b, rng, x + rng.normal(0, 0.5), y + rng.normal(0, 0.2), 0)
        # bushes / hedges in the terrain strip
        if terr_w[s] > 1.5:
            for _ in range(rng.poisson(8)):
                bx = rng.uniform(-extent, extent)
                if cross and in_cross(bx, 1):
                    continue
                by = s * (rw + side_w[s] + rng.uniform(0.6, terr_w[s] - 0.6))
                if rng.random() < 0.5:
                    rr = rng.uniform(0.4, 1.2)
                    b.ellipsoid((bx, by, rr * 0.6), (rr * rng.uniform(1, 2), rr, rr * 0.9), RAW["vegetation"], 0,
                                _refl(rng, "vegetation"))
                else:
                    b.box_on_ground(bx, by, 0.0, rng.uniform(0.6, 1.6), rng.uniform(2, 12), rng.uniform(0.5, 1.2), 0.0,
                                    RAW["vegetation"], 0, _refl(rng, "vegetation"))
        # street lights at the curb
        x = -extent + rng.uniform(0, 20)
        while x < extent:
            if not (cross and in_cross(x, 0.5)):
                b.cylinder(x, s * (rw + 0.35), 0.0, rng.uniform(5.0, 9.0), rng.uniform(0.07, 0.14), RAW["pole"], 0,
                           _refl(rng, "pole"))
            x += rng.uniform(15.0, 35.0)
        # parked cars (wide roads)
        if rw > 5.0 and rng.random() < 0.85:
            x = -70 + rng.uniform(0, 8)
            while x < 70:
                x += rng.uniform(0.8, 9.0)
                if cross and in_cross(x, 3):
                    x += 5
                    continue
                yaw = (0.0 if rng.random() < 0.7 else np.pi) + rng.normal(0, np.deg2rad(2))
                if rng.random() < 0.07:
                    L = _truck(b, rng, x + 4, s * (rw - 1.3), yaw, new_id())
                else:
                    L = _car(b, rng, x + 2.3, s * (rw - 1.05), yaw, new_id())
                x += L
    # traffic signs
    for _ in range(rng.poisson(2.0)):
        s = rng.choice([-1, 1])
        _sign(b, rng, rng.uniform(-50, 50), s * (rw + rng.uniform(0.3, 1.0)), rng.normal(0, 0.2))
    # moving traffic in the lanes
    for _ in range(rng.poisson(2.5)):
        y = rng.choice([-1, 1]) * rw / 2
        x = rng.uniform(-70, 70)
        yaw = (0.0 if y < 0 else np.pi) + rng.normal(0, 0.03)
        if rng.random() < 0.2:
            _truck(b, rng, x, y, yaw, new_id())
        else:
            _car(b, rng, x, y, yaw, new_id())
    if cross:
        for _ in range(rng.poisson(1.5)):
            _car(b, rng, xc + rng.choice([-1, 1]) * rw2 / 2, rng.uniform(-60, 60), np.pi / 2, new_id())
    # pedestrians on sidewalks and crossings
    for _ in range(rng.poisson(3.0)):
        s = rng.choice([-1, 1])
        _pedestrian(b, rng, rng.uniform(-45, 45), s * (rw + rng.uniform(0.3, side_w[s] - 0.3)), new_id())
    if cross:
        for _ in range(rng.poisson(1.0)):
            _pedestrian(b, rng, xc + rng.uniform(-rw2, rw2), rng.uniform(-rw, rw), new_id())

    _clear_ego_corridor(b, ego_y, ego_path)
    scene = b.build((RAW["terrain"], _refl(rng, "terrain")), bump_amp=0.06, rng=rng)
    return scene, ego_y


def industrial_scene(rng: np.random.Generator, extent: float = 90.0, ego_path: float = 12.0):
    """A substation-like yard: gravel, concrete lanes, equipment boxes, dense
    poles and gantries, fences, a few vehicles and workers.

    Returns (scene, ego_y).
    """
    b = SceneBuilder()
    new_id = _Ids()
    E = extent + 200
    lane = rng.uniform(2.5, 4.0)
    b.ground_rect(-E, E, -lane, lane, RAW["road"], _refl(rng, "road"))
    pitch = rng.uniform(18.0, 30.0)
    for k in range(-5, 6):  # cross lanes every `pitch` metres
        xk = k * pitch + rng.uniform(-2, 2)
        b.ground_rect(xk - 2.0, xk + 2.0, -E, E, RAW["road"], _refl(rng, "road"))
    ego_y = rng.uniform(-0.4, 0.4) * lane
    # equipment bays on both sides of the main lane
    for s in (-1, 1):
        y_in = lane + rng.uniform(2.0, 5.0)
        for k in range(-4, 5):
            cx = (k + 0.5) * pitch
            if abs(cx) > extent:
                continue
            kind = rng.random()
            if kind < 0.45:  # transformer-like boxes
                for _ in range(rng.integers(1, 3)):
                    L, W, H = rng.uniform(3, 8), rng.uniform(2, 5), rng.uniform(2.5, 5.5)
                    b.box_on_ground(cx + rng.uniform(-4, 4), s * (y_in + W / 2 + rng.uniform(0, 6)), 0.0, H, L, W,
                                    rng.normal(0, 0.05), RAW["building"], 0, _refl(rng, "building"))
            elif kind < 0.85:  # gantry: columns + horizontal beams (poles)
                ny = rng.integers(2, 4)
                h = rng.uniform(6.0, 12.0)
                ys = s * (y_in + np.arange(ny) * rng.uniform(4.0, 7.0))
                for xo in (-pitch * 0.3, pitch * 0.3):
                    for yy in ys:
                        b.cylinder(cx + xo, yy, 0.0, h, rng.uniform(0.12, 0.25), RAW["pole"], 0, _refl(rng, "pole"))
                for yy in ys:
                    b.box((cx, yy, h - 0.3), (pitch * 0.6, 0.3, 0.3), 0.0, RAW["pole"], 0, _refl(rng, "pole"))
                for _ in range(rng.integers(2, 6)):  # short equipment posts
                    b.cylinder(cx + rng.uniform(-pitch * 0.3, pitch * 0.3), s * (y_in + rng.uniform(0, 10)), 0.0,
                               rng.uniform(2.0, 4.5), rng.uniform(0.1, 0.3), RAW["pole"], 0, _refl(rng, "pole"))
            else:  # control building
                L, W, H = rng.uniform(10, 20), rng.uniform(6, 12), rng.uniform(4, 9)
                b.box_on_ground(cx, s * (y_in + W / 2), 0.0, H, L, W, 0.0, RAW["building"], 0, _refl(rng, "building"))
        # perimeter fence and wall
        fy = s * (y_in + rng.uniform(16.0, 24.0))
        b.box_on_ground(0.0, fy, 0.0, rng.uniform(1.8, 2.5), 2 * extent, 0.06, 0.0, RAW["fence"], 0,
                        _refl(rng, "fence"))
        if rng.random() < 0.5:
            b.box_on_ground(0.0, fy + s * rng.uniform(3, 6), 0.0, rng.uniform(2.5, 4.0), 2 * extent, 0.3, 0.0,
                            RAW["building"], 0, _refl(rng, "building"))
        # trees outside the fence
        x = -extent
        while x < extent:
            x += rng.uniform(8.0, 25.0)
            _tree(b, rng, x, fy + s * rng.uniform(2, 6), 0)
        # inner fences around bays
        for _ in range(rng.poisson(2)):
            b.box_on_ground(rng.uniform(-extent, extent), s * (y_in - 0.5), 0.0, rng.uniform(1.2, 2.0),
                            rng.uniform(5, 20), 0.05, 0.0, RAW["fence"], 0, _refl(rng, "fence"))
    # overhead gantries across the main lane and busbars along it (poles)
    for k in range(-4, 5):
        if rng.random() < 0.6:
            gx = k * pitch + rng.uniform(-3, 3)
            h = rng.uniform(7.0, 12.0)
            span = lane + rng.uniform(3.0, 8.0)
            for s in (-1, 1):
                b.cylinder(gx, s * span, 0.0, h, rng.uniform(0.15, 0.3), RAW["pole"], 0, _refl(rng, "pole"))
            b.box((gx, 0.0, h - 0.4), (0.5, 2 * span, 0.8), 0.0, RAW["pole"], 0, _refl(rng, "pole"))
    for _ in range(rng.integers(2, 6)):
        b.box((0.0, rng.uniform(-lane - 10, lane + 10), rng.uniform(6.0, 11.0)), (2 * extent, 0.12, 0.12), 0.0,
              RAW["pole"], 0, _refl(rng, "pole"))
    for _ in range(rng.poisson(1.2)):
        yaw = 0.0 if rng.random() < 0.5 else np.pi
        (_truck if rng.random() < 0.6 else _car)(b, rng, rng.uniform(-60, 60), rng.choice([-1, 1]) * lane * 0.5,
                                                 yaw, new_id())
    for _ in range(rng.poisson(2.0)):
        _pedestrian(b, rng, rng.uniform(-40, 40), rng.choice([-1, 1]) * rng.uniform(0.5, lane + 4), new_id())
    for _ in range(rng.poisson(1.0)):
        s = rng.choice([-1, 1])
        _sign(b, rng, rng.uniform(-40, 40), s * (lane + 0.5), np.pi / 2 * s)

    _clear_ego_corridor(b, ego_y, ego_path)
    scene = b.build((RAW["terrain"], _refl(rng, "terrain")), bump_amp=0.05, rng=rng)
    return scene, ego_y


def _clear_ego_corridor(b: SceneBuilder, ego_y: float, length: float, half_width: float = 1.4):
    """Remove primitives overlapping the ego vehicle's path x in [-5, length+5]."""

    def hit(x0, x1, y0, y1):
        return x1 > -5.0 and x0 < length + 5.0 and y1 > ego_y - half_width and y0 < ego_y + half_width

    b.remove_near(hit)


def make_scene(kind: str, rng: np.random.Generator, ego_path: float = 12.0) -> tuple[Scene, float]:
    if kind == "street":
        return street_scene(rng, ego_path=ego_path)
    if kind == "industrial":
        return industrial_scene(rng, ego_path=ego_path)
    raise ValueError(f"unknown scene {kind!r}; choose from {SCENES}")
