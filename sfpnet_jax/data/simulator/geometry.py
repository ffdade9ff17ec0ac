"""Analytic primitives and a vectorised NumPy ray caster.

All rays of a scan share one origin (the sensor), which makes every
per-primitive transform of the origin a [N]-vector op and every ray x
primitive test a [R, N] array op. Rays are processed in chunks to bound
memory (chunk x N float32 temporaries).

Primitives (world frame, z up, ground plane z = 0):
  * boxes: centre, half extents, yaw about z (oriented boxes);
  * vertical cylinders: centre xy, z0..z1, radius (side + top cap);
  * axis-aligned ellipsoids: centre, radii;
  * the ground plane z = 0, its label given by axis-aligned rectangles
    (later ones win) over a default, with an optional bump field on the
    default region (terrain roughness).
"""

from __future__ import annotations

import dataclasses

import numpy as np

_EPS = 1e-3


@dataclasses.dataclass
class Scene:
    """Geometry of one synthetic scene. Each primitive carries a raw label id,
    an instance id (0 = stuff) and a reflectivity in [0, 1]."""

    box_center: np.ndarray  # [Nb, 3]
    box_half: np.ndarray  # [Nb, 3]
    box_yaw: np.ndarray  # [Nb]
    box_attr: np.ndarray  # [Nb, 3] raw, instance, refl
    cyl_xy: np.ndarray  # [Nc, 2]
    cyl_z: np.ndarray  # [Nc, 2] z0, z1
    cyl_r: np.ndarray  # [Nc]
    cyl_attr: np.ndarray  # [Nc, 3]
    ell_center: np.ndarray  # [Ne, 3]
    ell_radii: np.ndarray  # [Ne, 3]
    ell_attr: np.ndarray  # [Ne, 3]
    ground_rects: np.ndarray  # [Ng, 4] xmin, xmax, ymin, ymax
    ground_attr: np.ndarray  # [Ng, 2] raw, refl
    ground_default: tuple[int, float]  # raw, refl of everything else
    bump_amp: float = 0.0  # metres, bumps (>= 0) on the default region
    bump_freq: np.ndarray | None = None  # [K, 2] spatial frequencies
    bump_phase: np.ndarray | None = None  # [K]

    @property
    def num_primitives(self) -> int:
        return len(self.box_center) + len(self.cyl_xy) + len(self.ell_center) + 1


class SceneBuilder:
    def __init__(self):
        self.boxes, self.cyls, self.ells, self.rects = [], [], [], []

    def box(self, center, size, yaw, raw, inst=0, refl=0.3):
        c = np.asarray(center, float)
        s = np.asarray(size, float)
        self.boxes.append((c, s / 2.0, float(yaw), (raw, inst, refl)))

    def box_on_ground(self, x, y, z0, z1, length, width, yaw, raw, inst=0, refl=0.3):
        """Box with footprint length (along yaw) x width, spanning z0..z1."""
        self.box((x, y, (z0 + z1) / 2), (length, width, z1 - z0), yaw, raw, inst, refl)

    def cylinder(self, x, y, z0, z1, r, raw, inst=0, refl=0.3):
        self.cyls.append(((x, y), (z0, z1), r, (raw, inst, refl)))

    def ellipsoid(self, center, radii, raw, inst=0, refl=0.3):
        self.ells.append((tuple(center), tuple(radii), (raw, inst, refl)))

    def ground_rect(self, xmin, xmax, ymin, ymax, raw, refl):
        self.rects.append(((xmin, xmax, ymin, ymax), (raw, refl)))

    def remove_near(self, keep_out, clearance: float = 3.0):
        """Drop primitives whose xy bounding rectangle hits keep_out(x0, x1, y0, y1)
        (primitives entirely above ``clearance`` metres are kept)."""

        def box_ok(b):
            (cx, cy, cz), (hx, hy, hz), yaw = b[0], b[1], b[2]
            if cz - hz > clearance:
                return True
            c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
            ex, ey = c * hx + s * hy, s * hx + c * hy
            return not keep_out(cx - ex, cx + ex, cy - ey, cy + ey)

        def cyl_ok(c):
            (x, y), (z0, _), r = c[0], c[1], c[2]
            return z0 > clearance or not keep_out(x - r, x + r, y - r, y + r)

        def ell_ok(e):
            (x, y, z), (rx, ry, rz) = e[0], e[1]
            return z - rz > clearance or not keep_out(x - rx, x + rx, y - ry, y + ry)

        self.boxes = [b for b in self.boxes if box_ok(b)]
        self.cyls = [c for c in self.cyls if cyl_ok(c)]
        self.ells = [e for e in self.ells if ell_ok(e)]

    def build(self, ground_default, bump_amp=0.0, rng=None) -> Scene:
        f32 = np.float32

        def arr(x, shape):
            return np.asarray(x, f32).reshape(shape)

        nb, nc, ne, ng = len(self.boxes), len(self.cyls), len(self.ells), len(self.rects)
        if bump_amp > 0:
            rng = rng or np.random.default_rng(0)
            k = 6
            ang = rng.uniform(0, np.pi, k)
            wl = rng.uniform(1.5, 8.0, k)
            freq = np.stack([np.cos(ang), np.sin(ang)], 1) * (2 * np.pi / wl)[:, None]
            phase = rng.uniform(0, 2 * np.pi, k)
        else:
            freq = phase = None
        return Scene(
            box_center=arr([b[0] for b in self.boxes], (nb, 3)),
            box_half=arr([b[1] for b in self.boxes], (nb, 3)),
            box_yaw=arr([b[2] for b in self.boxes], (nb,)),
            box_attr=arr([b[3] for b in self.boxes], (nb, 3)),
            cyl_xy=arr([c[0] for c in self.cyls], (nc, 2)),
            cyl_z=arr([c[1] for c in self.cyls], (nc, 2)),
            cyl_r=arr([c[2] for c in self.cyls], (nc,)),
            cyl_attr=arr([c[3] for c in self.cyls], (nc, 3)),
            ell_center=arr([e[0] for e in self.ells], (ne, 3)),
            ell_radii=arr([e[1] for e in self.ells], (ne, 3)),
            ell_attr=arr([e[2] for e in self.ells], (ne, 3)),
            ground_rects=arr([r[0] for r in self.rects], (ng, 4)),
            ground_attr=arr([r[1] for r in self.rects], (ng, 2)),
            ground_default=ground_default,
            bump_amp=float(bump_amp),
            bump_freq=freq,
            bump_phase=phase,
        )


def _cull(scene: Scene, origin: np.ndarray, max_range: float, forward: np.ndarray | None):
    """Indices of primitives that can be hit within max_range (and, for a
    forward-looking sensor, that are not entirely behind it)."""

    def keep(xy, rad):
        d = xy - origin[None, :2]
        ok = np.hypot(d[:, 0], d[:, 1]) - rad < max_range
        if forward is not None:
            ok &= d @ forward[:2] + rad > 0
        return np.flatnonzero(ok)

    bh = np.hypot(scene.box_half[:, 0], scene.box_half[:, 1])
    return (
        keep(scene.box_center[:, :2], bh),
        keep(scene.cyl_xy, scene.cyl_r),
        keep(scene.ell_center[:, :2],
             np.max(scene.ell_radii[:, :2], axis=1) if len(scene.ell_radii) else scene.ell_radii[:, 0]),
    )


def _boxes_t(o, d, center, half, yaw):
    """[R, Nb] entry distances of rays (o, d) into oriented boxes (inf = miss)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rel = o[None, :] - center  # [Nb, 3]
    olx = rel[:, 0] * c + rel[:, 1] * s
    oly = -rel[:, 0] * s + rel[:, 1] * c
    olz = rel[:, 2]
    dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    dlx = dx * c + dy * s
    dly = -dx * s + dy * c
    tnear = np.full((d.shape[0], center.shape[0]), -np.inf, np.float32)
    tfar = np.full_like(tnear, np.inf)
    for dl, ol, h in ((dlx, olx, half[:, 0]), (dly, oly, half[:, 1]), (dz, olz, half[:, 2])):
        inv = 1.0 / dl
        ta = (-h - ol) * inv
        tb = (h - ol) * inv
        np.maximum(tnear, np.minimum(ta, tb), out=tnear)
        np.minimum(tfar, np.maximum(ta, tb), out=tfar)
    hit = (tnear <= tfar) & (tnear > _EPS)
    return np.where(hit, tnear, np.inf)


def _cyl_t(o, d, xy, z, r):
    """[R, Nc] distances to vertical finite cylinders (side and top cap)."""
    dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    ox = o[0] - xy[:, 0]
    oy = o[1] - xy[:, 1]
    a = dx * dx + dy * dy  # [R, 1]
    b = 2.0 * (dx * ox + dy * oy)  # [R, Nc]
    cc = ox * ox + oy * oy - r * r  # [Nc]
    disc = b * b - 4.0 * a * cc
    sq = np.sqrt(np.maximum(disc, 0.0))
    t_side = (-b - sq) / (2.0 * a)
    zs = o[2] + t_side * dz
    ok = (disc >= 0) & (t_side > _EPS) & (zs >= z[:, 0]) & (zs <= z[:, 1])
    t = np.where(ok, t_side, np.inf)
    t_cap = (z[:, 1] - o[2]) / dz  # [R, Nc]
    px = ox + t_cap * dx
    py = oy + t_cap * dy
    ok = (t_cap > _EPS) & (px * px + py * py <= r * r)
    return np.minimum(t, np.where(ok, t_cap, np.inf))


def _ell_t(o, d, center, radii):
    """[R, Ne] distances to axis-aligned ellipsoids."""
    inv = 1.0 / radii  # [Ne, 3]
    ol = (o[None, :] - center) * inv  # [Ne, 3]
    dlx = d[:, 0:1] * inv[:, 0]
    dly = d[:, 1:2] * inv[:, 1]
    dlz = d[:, 2:3] * inv[:, 2]
    a = dlx * dlx + dly * dly + dlz * dlz
    b = 2.0 * (dlx * ol[:, 0] + dly * ol[:, 1] + dlz * ol[:, 2])
    cc = (ol * ol).sum(1) - 1.0
    disc = b * b - 4.0 * a * cc
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    return np.where((disc >= 0) & (t > _EPS), t, np.inf)


def _ground_bump(scene: Scene, x, y):
    if scene.bump_amp <= 0:
        return np.zeros_like(x)
    arg = x[:, None] * scene.bump_freq[:, 0] + y[:, None] * scene.bump_freq[:, 1] + scene.bump_phase
    return scene.bump_amp * (0.5 + 0.5 * np.sin(arg).mean(1))


def cast_rays(
    scene: Scene,
    origin: np.ndarray,
    dirs: np.ndarray,
    max_range: float,
    forward: np.ndarray | None = None,
    chunk: int = 4096,
):
    """Closest hit of every ray.

    Args:
      origin: [3] sensor position (world); dirs: [R, 3] unit directions.
      forward: optional unit vector; primitives entirely behind it are culled.
    Returns:
      t [R] (inf = no hit within max_range), normal [R, 3], raw [R] int32,
      instance [R] int32, refl [R] float32.
    """
    o = np.asarray(origin, np.float32)
    dirs = np.asarray(dirs, np.float32)
    R = dirs.shape[0]
    ib, ic, ie = _cull(scene, o, max_range, forward)
    bc, bh, by, ba = scene.box_center[ib], scene.box_half[ib], scene.box_yaw[ib], scene.box_attr[ib]
    cxy, cz, cr, ca = scene.cyl_xy[ic], scene.cyl_z[ic], scene.cyl_r[ic], scene.cyl_attr[ic]
    ec, er, ea = scene.ell_center[ie], scene.ell_radii[ie], scene.ell_attr[ie]

    t_best = np.full(R, np.inf, np.float32)
    kind = np.full(R, -1, np.int8)  # 0 ground, 1 box, 2 cyl, 3 ell
    idx = np.zeros(R, np.int32)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # ground plane
        tg = np.where(dirs[:, 2] < -1e-6, -o[2] / dirs[:, 2], np.inf).astype(np.float32)
        sel = tg < t_best
        t_best[sel], kind[sel] = tg[sel], 0
        for s in range(0, R, chunk):
            d = dirs[s : s + chunk]
            tb = t_best[s : s + chunk]
            kd = kind[s : s + chunk]
            ix = idx[s : s + chunk]
            for k, n, fn in (
                (1, len(ib), lambda: _boxes_t(o, d, bc, bh, by)),
                (2, len(ic), lambda: _cyl_t(o, d, cxy, cz, cr)),
                (3, len(ie), lambda: _ell_t(o, d, ec, er)),
            ):
                if n == 0:
                    continue
                tt = fn()
                j = np.argmin(tt, axis=1)
                tj = tt[np.arange(tt.shape[0]), j]
                better = tj < tb
                tb[better], kd[better], ix[better] = tj[better], k, j[better]
    t_best[t_best > max_range] = np.inf
    kind[~np.isfinite(t_best)] = -1

    normal = np.zeros((R, 3), np.float32)
    raw = np.zeros(R, np.int32)
    inst = np.zeros(R, np.int32)
    refl = np.zeros(R, np.float32)
    p = o[None, :] + dirs * np.where(np.isfinite(t_best), t_best, 0)[:, None]

    m = np.flatnonzero(kind == 0)
    if m.size:
        gx, gy = p[m, 0], p[m, 1]
        g_raw = np.full(m.size, scene.ground_default[0], np.int32)
        g_refl = np.full(m.size, scene.ground_default[1], np.float32)
        default = np.ones(m.size, bool)
        for (x0, x1, y0, y1), (r_, f_) in zip(scene.ground_rects, scene.ground_attr):
            inside = (gx >= x0) & (gx <= x1) & (gy >= y0) & (gy <= y1)
            g_raw[inside], g_refl[inside], default[inside] = int(r_), f_, False
        if scene.bump_amp > 0 and default.any():
            # bumps (>= 0) on the default region: intersect the raised plane
            dm = m[default]
            h = _ground_bump(scene, gx[default], gy[default]).astype(np.float32)
            t_new = np.maximum((h - o[2]) / dirs[dm, 2], 0.5 * t_best[dm])
            t_best[dm] = t_new
        normal[m] = (0.0, 0.0, 1.0)
        raw[m], refl[m] = g_raw, g_refl
    m = np.flatnonzero(kind == 1)
    if m.size:
        j = idx[m]
        c, s_ = np.cos(by[j]), np.sin(by[j])
        rel = p[m] - bc[j]
        lx = rel[:, 0] * c + rel[:, 1] * s_
        ly = -rel[:, 0] * s_ + rel[:, 1] * c
        q = np.abs(np.stack([lx, ly, rel[:, 2]], 1)) / bh[j]
        ax = np.argmax(q, 1)
        sign = np.sign(np.stack([lx, ly, rel[:, 2]], 1)[np.arange(m.size), ax])
        nl = np.zeros((m.size, 3), np.float32)
        nl[np.arange(m.size), ax] = sign
        normal[m, 0] = nl[:, 0] * c - nl[:, 1] * s_
        normal[m, 1] = nl[:, 0] * s_ + nl[:, 1] * c
        normal[m, 2] = nl[:, 2]
        raw[m], inst[m], refl[m] = ba[j, 0], ba[j, 1], ba[j, 2]
    m = np.flatnonzero(kind == 2)
    if m.size:
        j = idx[m]
        rx = p[m, 0] - cxy[j, 0]
        ry = p[m, 1] - cxy[j, 1]
        rad = np.hypot(rx, ry)
        cap = (p[m, 2] > cz[j, 1] - 2e-3) & (rad < cr[j] * 0.999)
        n = np.stack([rx / np.maximum(rad, 1e-6), ry / np.maximum(rad, 1e-6), np.zeros_like(rx)], 1)
        n[cap] = (0.0, 0.0, 1.0)
        normal[m] = n
        raw[m], inst[m], refl[m] = ca[j, 0], ca[j, 1], ca[j, 2]
    m = np.flatnonzero(kind == 3)
    if m.size:
        j = idx[m]
        n = (p[m] - ec[j]) / (er[j] ** 2)
        normal[m] = n / np.linalg.norm(n, axis=1, keepdims=True)
        raw[m], inst[m], refl[m] = ea[j, 0], ea[j, 1], ea[j, 2]
    return t_best, normal, raw, inst, refl
