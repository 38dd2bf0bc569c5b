"""Ray casting for the synthetic rooms of `scene_renderer` (and `long_sequences`): where a ray meets the room, and
the colour it sees there.

A scene is the dict that `scene_renderer` draws (room box, floor boxes, a tilted panel, a sphere, per-surface
textures and light). `intersect` returns, for every ray, the distance to the nearest hit, the surface hit, its normal
and texture coordinates (vectorised over all rays); `shade` maps a hit to RGB with the surface's procedural
texture (checkerboard, stripes, value noise on a ``NOISE_GRID`` lattice, or flat colour) and Lambertian light.
`look_rotation` builds the camera-to-world rotations of a camera looking along a direction.

Conventions as `scene_renderer`: OpenCV cameras, world y pointing down. Shape symbols: ``N`` frames, ``R`` rays.
"""

from __future__ import annotations

import numpy as np

__all__ = ["EPS", "NOISE_GRID", "intersect", "look_rotation", "shade"]

#: Side of the value-noise lattice of the "noise" texture (the scenes draw one lattice per surface).
NOISE_GRID = 32
#: Below this a ray direction component or a plane's denominator counts as zero.
EPS = 1e-9


def look_rotation(forward: np.ndarray) -> np.ndarray:
    """``[N, 3, 3]`` camera-to-world rotations whose z axis is ``forward`` and y axis points down-ish."""
    forward = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    down = np.broadcast_to(np.array([0.0, 1.0, 0.0]), forward.shape)
    right = np.cross(down, forward)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    camera_down = np.cross(forward, right)
    return np.stack([right, camera_down, forward], axis=-1)


def intersect(scene: dict, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, ...]:
    """Nearest hit of every ray: ``(t [R], surface id [R], normal [R, 3], texture uv [R, 2])``."""
    num_rays = directions.shape[0]
    safe = np.where(np.abs(directions) < EPS, EPS, directions)
    inverse = 1.0 / safe

    # Room: the rays start inside, so the hit is the exit of the box [-half, half].
    half = scene["half"]
    t_axes = np.maximum((-half - origins) * inverse, (half - origins) * inverse)  # [R, 3]
    axis = np.argmin(t_axes, axis=1)
    best_t = t_axes[np.arange(num_rays), axis]
    sign = np.sign(safe[np.arange(num_rays), axis])
    best_id = axis * 2 + (sign < 0)  # faces 0..5
    best_normal = np.zeros((num_rays, 3))
    best_normal[np.arange(num_rays), axis] = -sign

    # Boxes: slab test, vectorised over rays x boxes.
    t1 = (scene["boxes_lo"][None] - origins[:, None]) * inverse[:, None]  # [R, B, 3]
    t2 = (scene["boxes_hi"][None] - origins[:, None]) * inverse[:, None]
    t_near_axes = np.minimum(t1, t2)
    t_near = t_near_axes.max(axis=2)
    t_far = np.maximum(t1, t2).min(axis=2)
    hit = (t_near <= t_far) & (t_near > 1e-6)
    t_box = np.where(hit, t_near, np.inf)
    box = np.argmin(t_box, axis=1)
    t_box_best = t_box[np.arange(num_rays), box]
    closer = t_box_best < best_t
    box_axis = np.argmax(t_near_axes[np.arange(num_rays), box], axis=1)
    box_normal = np.zeros((num_rays, 3))
    box_normal[np.arange(num_rays), box_axis] = -np.sign(safe[np.arange(num_rays), box_axis])
    best_t = np.where(closer, t_box_best, best_t)
    best_id = np.where(closer, 6 + box, best_id)
    best_normal = np.where(closer[:, None], box_normal, best_normal)

    # Tilted panel: plane hit inside a rectangle.
    axes = scene["panel_axes"]
    panel_normal = np.cross(axes[0], axes[1])
    denominator = directions @ panel_normal
    t_panel = ((scene["panel_center"] - origins) @ panel_normal) / np.where(
        np.abs(denominator) < EPS, EPS, denominator
    )
    local = (origins + t_panel[:, None] * directions - scene["panel_center"]) @ axes.T  # [R, 2]
    panel_hit = (t_panel > 1e-6) & (np.abs(local) <= scene["panel_half"]).all(axis=1) & (t_panel < best_t)
    best_t = np.where(panel_hit, t_panel, best_t)
    num_boxes = scene["boxes_lo"].shape[0]  # surface ids: 6 room faces, the boxes, the panel, the sphere
    best_id = np.where(panel_hit, 6 + num_boxes, best_id)
    best_normal = np.where(panel_hit[:, None], panel_normal * -np.sign(denominator)[:, None], best_normal)

    # Sphere.
    offset = origins - scene["sphere_center"]
    a = np.sum(directions**2, axis=1)
    b = 2 * np.sum(offset * directions, axis=1)
    c = np.sum(offset**2, axis=1) - scene["sphere_radius"] ** 2
    discriminant = b**2 - 4 * a * c
    t_sphere = (-b - np.sqrt(np.maximum(discriminant, 0))) / (2 * a)
    sphere_hit = (discriminant > 0) & (t_sphere > 1e-6) & (t_sphere < best_t)
    best_t = np.where(sphere_hit, t_sphere, best_t)
    best_id = np.where(sphere_hit, 7 + num_boxes, best_id)
    points = origins + best_t[:, None] * directions
    sphere_normal = (points - scene["sphere_center"]) / scene["sphere_radius"]
    best_normal = np.where(sphere_hit[:, None], sphere_normal, best_normal)

    # Texture coordinates: the two world axes spanning axis-aligned faces, panel-local or spherical otherwise.
    dominant = np.argmax(np.abs(best_normal), axis=1)
    uv_axes = np.array([[1, 2], [0, 2], [0, 1]])[dominant]
    uv = np.take_along_axis(points, uv_axes, axis=1)
    uv = np.where(panel_hit[:, None], local, uv)
    spherical = np.stack(
        [np.arctan2(sphere_normal[:, 2], sphere_normal[:, 0]), np.arcsin(np.clip(sphere_normal[:, 1], -1, 1))], axis=1
    )
    uv = np.where(sphere_hit[:, None], spherical * scene["sphere_radius"] * 2, uv)
    return best_t, best_id, best_normal, uv


def shade(scene: dict, surface: np.ndarray, normal: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``[R, 3]`` float RGB in [0, 1] from procedural textures and Lambert shading."""
    frequency = scene["frequencies"][surface][:, None]
    scaled = uv * frequency
    checker = (np.floor(scaled[:, 0]) + np.floor(scaled[:, 1])) % 2
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * (scaled[:, 0] + 0.5 * scaled[:, 1]))
    # Smooth value noise: bilinear interpolation in a per-surface random lattice (wrapping).
    grid = scaled * 2.0
    base = np.floor(grid).astype(np.int64)
    fraction = grid - base
    fraction = fraction * fraction * (3 - 2 * fraction)
    i0, j0 = base[:, 0] % NOISE_GRID, base[:, 1] % NOISE_GRID
    i1, j1 = (i0 + 1) % NOISE_GRID, (j0 + 1) % NOISE_GRID
    lattice = scene["noise"]
    noise = (
        lattice[surface, i0, j0] * (1 - fraction[:, 0]) * (1 - fraction[:, 1])
        + lattice[surface, i1, j0] * fraction[:, 0] * (1 - fraction[:, 1])
        + lattice[surface, i0, j1] * (1 - fraction[:, 0]) * fraction[:, 1]
        + lattice[surface, i1, j1] * fraction[:, 0] * fraction[:, 1]
    )
    kind = scene["textures"][surface]
    mix = np.select([kind == 0, kind == 1, kind == 2], [checker, stripes, noise], default=0.0)
    albedo = scene["colors_a"][surface] * (1 - mix[:, None]) + scene["colors_b"][surface] * mix[:, None]
    lambert = np.abs(normal @ scene["light"])  # two-sided: every visible face gets some light
    return np.clip(albedo * (0.35 + 0.65 * lambert[:, None]), 0.0, 1.0)
