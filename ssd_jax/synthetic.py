"""Deterministic synthetic RGB-D scenes, ray-cast with numpy (for demos, tests and smoke runs).

Rooms (floor, ceiling, walls, boxes, spheres) and streets (road, facades, car-like boxes, poles,
sky with no depth). Colours come from each surface's material, a texture in world coordinates and
Lambert shading, so the image carries the geometry (edges, orientation, texture scale) that a
depth network can learn from. Depth is planar depth (along the optical axis) in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SKY = -1  # surface id of "no hit"


@dataclass
class _Hit:
    t: np.ndarray  # [N] ray parameter (inf = no hit)
    normal: np.ndarray  # [N, 3]
    surface: np.ndarray  # [N] int


def _rays(h: int, w: int, fov_deg: float, pitch: float) -> np.ndarray:
    f = 0.5 * w / np.tan(np.deg2rad(fov_deg) / 2)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.stack([(xs + 0.5 - w / 2) / f, (ys + 0.5 - h / 2) / f, np.ones_like(xs)], -1).reshape(-1, 3)
    c, s = np.cos(pitch), np.sin(pitch)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])  # camera -> world (y down, z forward)
    return d, d @ rot.T


def _update(hit: _Hit, t, normal, surface_id):
    better = (t > 1e-6) & (t < hit.t)
    hit.t = np.where(better, t, hit.t)
    hit.normal = np.where(better[:, None], normal, hit.normal)
    hit.surface = np.where(better, surface_id, hit.surface)


def _plane(hit, o, d, n, offset, sid):
    n = np.asarray(n, float)
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (offset - o @ n) / denom
    t = np.where(np.abs(denom) > 1e-9, t, np.inf)
    _update(hit, t, np.broadcast_to(-np.sign(denom)[:, None] * n, d.shape), sid)


def _box(hit, o, d, lo, hi, sid):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0, t1 = (np.asarray(lo) - o) * inv, (np.asarray(hi) - o) * inv
    tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
    t_near, t_far = np.nanmax(tmin, 1), np.nanmin(tmax, 1)
    ok = (t_near <= t_far) & (t_far > 0)
    t = np.where(ok, t_near, np.inf)
    axis = np.nanargmax(tmin, 1)
    normal = np.zeros_like(d)
    normal[np.arange(len(d)), axis] = -np.sign(d[np.arange(len(d)), axis])
    _update(hit, t, normal, sid)


def _sphere(hit, o, d, centre, radius, sid):
    oc = o - np.asarray(centre)
    b = d @ oc
    c = oc @ oc - radius ** 2
    a = np.einsum("ij,ij->i", d, d)
    disc = b * b - a * c
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    p = o + t[:, None] * d
    _update(hit, t, (p - centre) / radius, sid)


def render_scene(index: int, kind: str, h: int, w: int, seed: int = 0):
    """One scene: ``(rgb uint8 [H, W, 3], depth float32 [H, W] metres, 0 = sky/no depth)``."""
    rng = np.random.default_rng([seed, index, 0 if kind == "room" else 1])
    pitch = rng.uniform(-0.15, 0.25)
    d_cam, d = _rays(h, w, rng.uniform(55, 75), pitch)
    o = np.zeros(3)
    hit = _Hit(np.full(len(d), np.inf), np.zeros_like(d), np.full(len(d), SKY))
    colours, textures = [], []

    def material():
        colours.append(rng.uniform(0.15, 1.0, 3))
        textures.append((rng.integers(0, 3), rng.uniform(0.3, 1.5)))
        return len(colours) - 1

    if kind == "room":
        width, height, depth = rng.uniform(4, 8), rng.uniform(2.5, 3.5), rng.uniform(5, 12)
        cam_h = rng.uniform(1.2, 1.8)
        x0 = rng.uniform(-0.3, 0.3) * width
        _plane(hit, o, d, (0, 1, 0), cam_h, material())  # floor (y down)
        _plane(hit, o, d, (0, 1, 0), cam_h - height, material())  # ceiling
        _plane(hit, o, d, (1, 0, 0), x0 - width / 2, material())
        _plane(hit, o, d, (1, 0, 0), x0 + width / 2, material())
        _plane(hit, o, d, (0, 0, 1), depth, material())  # back wall
        for _ in range(rng.integers(2, 6)):
            size = rng.uniform(0.3, 1.2, 3)
            cx, cz = rng.uniform(-width / 2 + 0.5, width / 2 - 0.5) + x0, rng.uniform(1.5, depth - 0.5)
            lo = np.array([cx - size[0] / 2, cam_h - size[1], cz - size[2] / 2])
            _box(hit, o, d, lo, lo + size, material())
        for _ in range(rng.integers(1, 3)):
            r = rng.uniform(0.2, 0.6)
            _sphere(hit, o, d, np.array([rng.uniform(-width / 3, width / 3) + x0, cam_h - r, rng.uniform(2, depth - 1)]),
                    r, material())
    else:  # street
        cam_h = rng.uniform(1.4, 2.0)
        road_half = rng.uniform(4, 8)
        _plane(hit, o, d, (0, 1, 0), cam_h, material())  # road
        _plane(hit, o, d, (1, 0, 0), -road_half - rng.uniform(0, 3), material())  # facades
        _plane(hit, o, d, (1, 0, 0), road_half + rng.uniform(0, 3), material())
        for _ in range(rng.integers(2, 6)):  # cars
            size = np.array([rng.uniform(1.6, 2.0), rng.uniform(1.3, 1.8), rng.uniform(3.5, 4.8)])
            lo = np.array([rng.uniform(-road_half + 0.5, road_half - 2.5), cam_h - size[1], rng.uniform(4, 45)])
            _box(hit, o, d, lo, lo + size, material())
        for _ in range(rng.integers(1, 4)):  # poles
            x = rng.choice([-1, 1]) * (road_half - 0.3)
            lo = np.array([x - 0.1, cam_h - 4.0, rng.uniform(5, 40)])
            _box(hit, o, d, lo, lo + np.array([0.2, 4.0, 0.2]), material())
        far = 120.0  # beyond this the street fades into "sky": no depth, like VKITTI's sky
        hit.surface = np.where(hit.t * d_cam[:, 2] > far, SKY, hit.surface)
        hit.t = np.where(hit.surface == SKY, np.inf, hit.t)

    p = o + np.where(np.isfinite(hit.t), hit.t, 0)[:, None] * d
    light = np.array([0.4, -1.0, -0.3])
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.clip(-(hit.normal @ light), 0, 1)
    rgb = np.zeros((len(d), 3))
    for sid in range(len(colours)):
        m = hit.surface == sid
        if not m.any():
            continue
        pattern, scale = textures[sid]
        q = p[m] / scale
        if pattern == 0:  # checker
            tex = 0.6 + 0.4 * ((np.floor(q[:, 0]) + np.floor(q[:, 1]) + np.floor(q[:, 2])) % 2)
        elif pattern == 1:  # stripes
            tex = 0.7 + 0.3 * np.sin(2 * np.pi * (q[:, 0] + q[:, 2]))
        else:  # smooth blotches
            tex = 0.75 + 0.25 * np.sin(3 * q[:, 0]) * np.cos(2 * q[:, 1] + q[:, 2])
        rgb[m] = colours[sid] * (shade[m] * tex)[:, None]
    sky = hit.surface == SKY
    rgb[sky] = np.array([0.55, 0.7, 0.95]) * (0.8 + 0.2 * np.clip(-d[sky, 1], 0, 1))[:, None]
    fog = np.exp(-np.where(sky, 0, hit.t) / 200.0)[:, None]
    rgb = rgb * fog + (1 - fog) * 0.7
    depth = np.where(sky, 0.0, hit.t * d_cam[:, 2])
    return ((np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(h, w, 3),
            depth.astype(np.float32).reshape(h, w))


# The demo's held-out scenes (``python -m train.run``'s evaluation, ``eval.prepare --dataset synthetic``
# and the sample in ``samples/``): rooms rendered with seed ``seed + HELD_OUT_SEED``, their depth
# kept in millimetres (the Hypersim layout's uint16 PNG), and points drawn at HELD_OUT_DENSITY.
HELD_OUT_SEED = 10_000
HELD_OUT_DENSITY = 0.01
HELD_OUT_POINTS_SEED = 1234
HELD_OUT_SIZE = (64, 64)  # (H, W): the demo's training size
HYPERSIM_MAX_DEPTH = 65.0  # metres: the Hypersim reader's valid range is (1e-5, 65)


def sample_sparse(valid: np.ndarray, density: float, rng: np.random.Generator) -> np.ndarray:
    """``round(density * H * W)`` points drawn uniformly among valid GT pixels (at least 2): bool ``[H, W]``."""
    idx = np.flatnonzero(valid)
    k = int(min(len(idx), max(2, round(density * valid.size))))
    mask = np.zeros(valid.size, bool)
    mask[rng.choice(idx, k, replace=False)] = True
    return mask.reshape(valid.shape)


def held_out_points(valid: np.ndarray, index: int, density: float = HELD_OUT_DENSITY) -> np.ndarray:
    """The held-out scene ``index``'s sparse points: bool ``[H, W]``, seeded by the scene's index."""
    return sample_sparse(valid, density, np.random.default_rng([HELD_OUT_POINTS_SEED, index]))


def held_out_scene(index: int, size: tuple[int, int] = HELD_OUT_SIZE, seed: int = 0,
                   density: float = HELD_OUT_DENSITY) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The demo's held-out scene ``index`` as ``train.run`` scores it: ``(rgb uint8 [H, W, 3], gt float32
    [H, W] metres (0 = no depth), sparse float32 [H, W] metres (0 = missing))``; ``seed``: the run's."""
    rgb, depth = render_scene(index, "room", size[0], size[1], seed + HELD_OUT_SEED)
    depth = (np.round(depth * 1000).astype(np.uint16) / 1000.0).astype(np.float32)  # as the PNG stores it
    valid = (depth > 1e-5) & (depth < HYPERSIM_MAX_DEPTH)
    gt = np.where(valid, depth, 0.0).astype(np.float32)
    sparse = np.where(held_out_points(valid, index, density), gt, 0.0).astype(np.float32)
    return rgb, gt, sparse
