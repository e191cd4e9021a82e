"""A small ray caster for procedural scenes with exact depth.

Scenes are axis-aligned boxes seen from a pinhole camera at the origin,
looking down +z with y pointing down (the camera frame of KITTI). Every pixel
gets the z-depth of the nearest surface, so depth is analytic, and textures
are functions of world position, so their scale in the image follows
perspective just as in a photograph: the cue a depth network learns from.

numpy only; one 1242x375 frame takes a fraction of a second.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera at `position`, axis-aligned with the world."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    def moved(self, dx=0.0, dy=0.0, dz=0.0) -> Camera:
        x, y, z = self.position
        return dataclasses.replace(self, position=(x + dx, y + dy, z + dz))


@dataclasses.dataclass(frozen=True)
class Box:
    """An axis-aligned box `[lo, hi]` with a material (see `_MATERIALS`).

    `inside=True` makes a room: rays start inside and hit its far walls.
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    material: str
    color: tuple[float, float, float] = (0.5, 0.5, 0.5)
    inside: bool = False


@dataclasses.dataclass(frozen=True)
class Scene:
    """Boxes, an optional ground plane at `ground_y` (y down), and a sky colour."""

    boxes: tuple[Box, ...]
    ground_y: float | None = None
    ground_material: str = "road"
    sky_top: tuple[float, float, float] = (0.35, 0.55, 0.85)
    sky_horizon: tuple[float, float, float] = (0.8, 0.85, 0.9)
    light: tuple[float, float, float] = (0.35, -1.0, -0.45)
    fog_m: float = 250.0
    seed: int = 0


_LATTICE = np.random.default_rng(20200901).random((256, 256)).astype(np.float32)


def _hash(ix, iy, seed):
    """A fixed random lattice, shifted per seed: cheaper than hashing every corner."""
    seed = int(seed)
    return _LATTICE[(ix.astype(np.int64) + seed * 7919) & 255, (iy.astype(np.int64) + seed * 104729) & 255]


def value_noise(u, v, seed=0, octaves=2):
    """Smooth value noise in [0, 1] of continuous coordinates (world metres)."""
    total, amplitude, norm = 0.0, 1.0, 0.0
    for octave in range(octaves):
        iu, iv = np.floor(u), np.floor(v)
        fu, fv = u - iu, v - iv
        fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
        a, b = _hash(iu, iv, seed + octave), _hash(iu + 1, iv, seed + octave)
        c, d = _hash(iu, iv + 1, seed + octave), _hash(iu + 1, iv + 1, seed + octave)
        total = total + amplitude * ((a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv)
        norm += amplitude
        u, v, amplitude = u * 2.03, v * 2.03, amplitude * 0.5
    return total / norm


def _surface_coords(points, normal_axis):
    """Two in-surface world coordinates of each point, by the axis of its normal."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return np.where(normal_axis == 0, z, x), np.where(normal_axis == 1, z, y)


def _shade_material(material, color, points, normal_axis, seed):
    u, v = _surface_coords(points, normal_axis)
    color = np.asarray(color, np.float64)
    grain = value_noise(u * 3.0, v * 3.0, seed)[:, None]
    if material == "road":
        x, z = points[:, 0], points[:, 2]
        asphalt = 0.25 + 0.12 * grain
        verge = np.stack([0.25 + 0.15 * grain[:, 0], 0.42 + 0.2 * grain[:, 0], 0.18 + 0.08 * grain[:, 0]], 1)
        lane = (np.abs(np.abs(x) - 1.8) < 0.08) & (np.mod(z, 6.0) < 3.0)
        out = np.where(np.abs(x)[:, None] < 4.5, np.repeat(asphalt, 3, 1), verge)
        return np.where(lane[:, None], 0.85, out)
    if material == "building":
        wu, wv = np.mod(u, 3.0), np.mod(v, 3.2)
        window = (wu > 0.8) & (wu < 2.2) & (wv > 0.9) & (wv < 2.3)
        facade = color * (0.75 + 0.35 * grain)
        return np.where(window[:, None], np.array([0.12, 0.16, 0.25]) + 0.1 * grain, facade)
    if material == "car":
        top = points[:, 1] < (np.min(points[:, 1]) if len(points) else 0) + 0.45
        body = color * (0.8 + 0.3 * grain)
        return np.where(top[:, None], np.array([0.1, 0.12, 0.15]), body)
    if material == "trunk":
        return color * (0.6 + 0.5 * value_noise(u * 12.0, v * 1.5, seed)[:, None])
    if material == "foliage":
        return color * (0.5 + 0.7 * value_noise(u * 6.0, v * 6.0, seed)[:, None])
    if material == "room":
        # Walls in `color`, a planked wooden floor (the face whose normal points up, -y), a white ceiling.
        floor = (normal_axis == 1) & (points[:, 1] > 0)  # the camera is at y = 0, above the floor
        ceiling = (normal_axis == 1) & ~floor
        plank = np.mod(np.floor(u / 0.2), 2.0)[:, None]
        wood = np.array([0.55, 0.38, 0.22]) * (0.75 + 0.15 * plank + 0.25 * grain)
        out = np.where(floor[:, None], wood, color * (0.85 + 0.2 * grain))
        return np.where(ceiling[:, None], 0.92 + 0.05 * grain, out)
    if material == "wood":
        return color * (0.7 + 0.4 * value_noise(u * 1.0, v * 20.0, seed)[:, None])
    # "paint": walls, ceilings, plain furniture.
    return color * (0.85 + 0.2 * grain)


def _screen_bounds(box: Box, origin: np.ndarray, camera: Camera) -> tuple[slice, slice]:
    """The image rows and columns a box can cover: its projected corners, or all when it reaches behind."""
    near = 0.05
    z_lo, z_hi = max(box.lo[2], origin[2] + near), box.hi[2]
    if box.inside:
        return slice(0, camera.height), slice(0, camera.width)
    if z_hi <= z_lo:  # entirely behind the camera
        return slice(0, 0), slice(0, 0)
    # Only the part in front of the near plane can be seen: clip the box there before projecting.
    corners = np.array(
        [[x, y, z] for x in (box.lo[0], box.hi[0]) for y in (box.lo[1], box.hi[1]) for z in (z_lo, z_hi)]
    ) - origin
    u = camera.fx * corners[:, 0] / corners[:, 2] + camera.cx
    v = camera.fy * corners[:, 1] / corners[:, 2] + camera.cy
    cols = slice(max(0, int(np.floor(u.min()))), min(camera.width, int(np.ceil(u.max())) + 1))
    rows = slice(max(0, int(np.floor(v.min()))), min(camera.height, int(np.ceil(v.max())) + 1))
    return rows, cols


def render(scene: Scene, camera: Camera, rng: np.random.Generator | None = None):
    """Ray-casts `scene` from `camera`.

    Returns:
        `(rgb, depth)`: (h, w, 3) uint8 and (h, w) float32 z-depth in metres,
        `inf` where a ray hits nothing (sky).
    """
    h, w = camera.height, camera.width
    dirs, hits = _cast(scene, camera)
    rgb = _shade(scene, np.asarray(camera.position, np.float32), dirs, *hits)
    if rng is not None:
        rgb = rgb + 0.01 * rng.standard_normal(rgb.shape, dtype=np.float32)
    rgb = np.clip(rgb.reshape(h, w, 3) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    depth = (hits[0] * dirs[:, 2]).reshape(h, w).astype(np.float32)
    return rgb, depth


def _cast(scene: Scene, camera: Camera):
    """Each pixel's ray `dirs` (N, 3) and what it hits first: `(t, object index, face axis, face sign)`, each (N,).

    `t` is inf and the index -1 where the ray hits nothing; the ground is
    object `len(scene.boxes)`.
    """
    h, w = camera.height, camera.width
    u, v = np.meshgrid(np.arange(w, dtype=np.float32) + 0.5, np.arange(h, dtype=np.float32) + 0.5)
    dirs = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    origin = np.asarray(camera.position, np.float32)
    best_t = np.full((h, w), np.inf, np.float32)
    best_id = np.full((h, w), -1)
    best_axis = np.zeros((h, w), np.int64)
    best_sign = np.zeros((h, w), np.float32)

    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        for index, box in enumerate(scene.boxes):
            rows, cols = _screen_bounds(box, origin, camera)
            if rows.start >= rows.stop or cols.start >= cols.stop:
                continue
            d, i = dirs[rows, cols], inv[rows, cols]
            t0 = (np.asarray(box.lo, np.float32) - origin) * i
            t1 = (np.asarray(box.hi, np.float32) - origin) * i
            t_min, t_max = np.minimum(t0, t1), np.maximum(t0, t1)
            near, far = t_min.max(-1), t_max.min(-1)
            if box.inside:
                t, axis = far, t_max.argmin(-1)
                hit = (near <= far) & (far > 1e-6)
            else:
                t, axis = near, t_min.argmax(-1)
                hit = (near <= far) & (near > 1e-6)
            sign = -np.sign(np.take_along_axis(d, axis[..., None], -1)[..., 0])
            view_t, view_id = best_t[rows, cols], best_id[rows, cols]
            view_axis, view_sign = best_axis[rows, cols], best_sign[rows, cols]
            closer = hit & (t < view_t)
            view_t[closer], view_id[closer] = t[closer], index
            view_axis[closer], view_sign[closer] = axis[closer], sign[closer]
        if scene.ground_y is not None:
            t = (scene.ground_y - origin[1]) / dirs[..., 1]
            closer = (dirs[..., 1] > 0) & (t > 1e-6) & (t < best_t)
            best_t[closer], best_id[closer] = t[closer], len(scene.boxes)
            best_axis[closer], best_sign[closer] = 1, -1.0

    hits = (best_t.reshape(-1), best_id.reshape(-1), best_axis.reshape(-1), best_sign.reshape(-1))
    return dirs.reshape(-1, 3), hits


def _shade(scene: Scene, origin, dirs, best_t, best_id, best_axis, best_sign) -> np.ndarray:
    """(N, 3) linear RGB in [0, 1]: the sky, and each hit's material, lit by the sun and fogged by distance."""
    # Sky: a vertical gradient, darker towards the zenith.
    elevation = np.clip(-dirs[:, 1] / np.linalg.norm(dirs, axis=1), 0, 1)[:, None]
    horizon, top = np.asarray(scene.sky_horizon, np.float32), np.asarray(scene.sky_top, np.float32)
    rgb = (1 - elevation) * horizon + elevation * top
    light = np.asarray(scene.light, np.float64)
    light = light / np.linalg.norm(light)
    materials = [(b.material, b.color) for b in scene.boxes] + [(scene.ground_material, (0.3, 0.3, 0.3))]
    for index, (material, color) in enumerate(materials):
        sel = np.nonzero(best_id == index)[0]
        if sel.size == 0:
            continue
        points = origin + dirs[sel] * best_t[sel, None]
        albedo = _shade_material(material, color, points, best_axis[sel], scene.seed + 13 * index)
        normal = np.zeros((sel.size, 3))
        normal[np.arange(sel.size), best_axis[sel]] = best_sign[sel]
        lambert = 0.45 + 0.55 * np.clip(normal @ light, 0, 1)[:, None]
        fog = 1.0 - np.exp(-best_t[sel, None] / scene.fog_m)
        rgb[sel] = (albedo * lambert) * (1 - fog) + np.asarray(scene.sky_horizon) * fog
    return rgb


def street_scene(rng: np.random.Generator, length_m: float = 120.0, camera_height_m: float = 1.65) -> Scene:
    """A road with parked cars, buildings on both sides and trees; ground at car height."""
    boxes = []
    palette = [(0.7, 0.1, 0.1), (0.1, 0.2, 0.6), (0.8, 0.8, 0.8), (0.15, 0.15, 0.15), (0.6, 0.5, 0.1)]
    for side in (-1, 1):
        z = rng.uniform(4, 12)
        while z < length_m + 60:
            depth_m, height_m = rng.uniform(8, 25), rng.uniform(6, 20)
            setback = rng.uniform(7.5, 12)
            x0, x1 = sorted((side * setback, side * (setback + 10)))
            color = tuple(rng.uniform(0.35, 0.85, 3))
            boxes.append(Box((x0, camera_height_m - height_m, z), (x1, camera_height_m, z + depth_m), "building",
                             color))
            z += depth_m + rng.uniform(0, 6)
        z = rng.uniform(3, 10)
        while z < length_m:
            x = side * rng.uniform(2.6, 3.4)
            w, car_m, hgt = rng.uniform(1.6, 1.9), rng.uniform(3.8, 4.8), rng.uniform(1.35, 1.6)
            color = palette[rng.integers(len(palette))]
            boxes.append(Box((x - w / 2, camera_height_m - hgt, z), (x + w / 2, camera_height_m, z + car_m), "car",
                             color))
            z += car_m + rng.uniform(2, 14)
        for z in rng.uniform(5, length_m, size=rng.integers(2, 6)):
            x = side * rng.uniform(5.0, 6.5)
            boxes.append(Box((x - 0.2, camera_height_m - 3.0, z - 0.2), (x + 0.2, camera_height_m, z + 0.2),
                             "trunk", (0.35, 0.25, 0.15)))
            boxes.append(Box((x - 1.5, camera_height_m - 6.0, z - 1.5), (x + 1.5, camera_height_m - 2.8, z + 1.5),
                             "foliage", (0.15, 0.4, 0.12)))
    return Scene(tuple(boxes), ground_y=camera_height_m, seed=int(rng.integers(1 << 30)))


def room_scene(rng: np.random.Generator, camera_height_m: float = 1.5) -> Scene:
    """An indoor room seen from inside, with furniture on the floor."""
    width, depth_m, height_m = rng.uniform(4, 9), rng.uniform(5, 14), rng.uniform(2.5, 3.3)
    x0 = -rng.uniform(0.3, 0.7) * width
    wall = tuple(rng.uniform(0.6, 0.95, 3))
    room = Box((x0, camera_height_m - height_m, -0.5), (x0 + width, camera_height_m, depth_m), "room", wall,
               inside=True)
    boxes = [room]
    for _ in range(rng.integers(2, 7)):
        w, length, hgt = rng.uniform(0.5, 2.2), rng.uniform(0.4, 1.2), rng.uniform(0.4, 2.0)
        x = rng.uniform(x0 + 0.1, x0 + width - w - 0.1)
        z = rng.uniform(1.5, depth_m - length - 0.1)
        material = "wood" if rng.random() < 0.6 else "paint"
        boxes.append(Box((x, camera_height_m - hgt, z), (x + w, camera_height_m, z + length), material,
                         tuple(rng.uniform(0.2, 0.8, 3))))
    return Scene(tuple(boxes), ground_y=None, fog_m=1e6, light=(0.2, -1.0, 0.3), seed=int(rng.integers(1 << 30)))
