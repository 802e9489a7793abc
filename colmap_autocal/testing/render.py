"""Render pinhole images of textured planar scenes (numpy ray casting).

Used to make the sample scenes (``sample_scenes/make_samples.py``) and by tests and
benchmarks that need images with a known calibration. Pixel convention is COLMAP's:
pixel (col, row) covers ``[col, col+1) x [row, row+1)``, so its centre is at
``(col + 0.5, row + 0.5)`` and ``x_pix ~ K [R | t] X`` in those coordinates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class TexturedPlane:
    """A rectangle ``origin + a u_axis + b v_axis``, ``0 <= a <= size[0]``, ``0 <= b <= size[1]``.

    ``texture`` (rows along ``v_axis``, columns along ``u_axis``, values in [0, 1])
    covers the rectangle exactly; its seed is kept so a scene can be stored as
    numbers and rebuilt with :func:`procedural_texture`.
    """

    origin: np.ndarray  # (3,)
    u_axis: np.ndarray  # (3,) unit
    v_axis: np.ndarray  # (3,) unit, orthogonal to u_axis
    size: tuple[float, float]
    texture_seed: int
    texels_per_unit: float
    shape_density: float  # shapes per texel of the texture
    texture: np.ndarray = field(repr=False, compare=False)  # (rows, cols, 3) float32

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u_axis, self.v_axis)

    def to_dict(self) -> dict:
        return {
            "origin": self.origin.tolist(),
            "u_axis": self.u_axis.tolist(),
            "v_axis": self.v_axis.tolist(),
            "size": list(self.size),
            "texture_seed": self.texture_seed,
            "texels_per_unit": self.texels_per_unit,
            "shape_density": self.shape_density,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "TexturedPlane":
        return make_plane(
            data["origin"], data["u_axis"], data["v_axis"], data["size"],
            texture_seed=data["texture_seed"], texels_per_unit=data["texels_per_unit"],
            shape_density=data["shape_density"],
        )


DEFAULT_SHAPE_DENSITY = 1 / 900


def make_plane(
    origin, u_axis, v_axis, size, *, texture_seed: int, texels_per_unit: float,
    shape_density: float = DEFAULT_SHAPE_DENSITY,
) -> TexturedPlane:
    """A textured rectangle; the texture is regenerated from its seed."""
    u = np.asarray(u_axis, float)
    v = np.asarray(v_axis, float)
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    if abs(u @ v) > 1e-12:
        raise ValueError("u_axis and v_axis must be orthogonal")
    size = (float(size[0]), float(size[1]))
    cols = max(8, int(round(size[0] * texels_per_unit)))
    rows = max(8, int(round(size[1] * texels_per_unit)))
    return TexturedPlane(
        origin=np.asarray(origin, float), u_axis=u, v_axis=v, size=size,
        texture_seed=int(texture_seed), texels_per_unit=float(texels_per_unit),
        shape_density=float(shape_density),
        texture=procedural_texture(texture_seed, rows, cols, shape_density=shape_density),
    )


def procedural_texture(
    seed: int, rows: int, cols: int, *, shape_density: float = DEFAULT_SHAPE_DENSITY
) -> np.ndarray:
    """A colour texture rich in blob-like and corner-like structure at many scales.

    Random filled ellipses and polygons of sizes from a few texels to a tenth of the
    texture, painted over smooth multi-scale noise, then blurred by one texel so that
    rendering it at about a texel per pixel does not alias. Nothing repeats, so SIFT
    matches are unambiguous.
    """
    rng = np.random.default_rng(seed)
    img = np.zeros((rows, cols, 3), np.float32)
    for octave in range(5):
        cell = max(2, min(rows, cols) // (2 ** (octave + 1)))
        coarse = rng.random((rows // cell + 2, cols // cell + 2, 3)).astype(np.float32)
        img += cv2.resize(coarse, (cols, rows), interpolation=cv2.INTER_CUBIC) / 2**octave
    img = (img - img.min()) / (img.max() - img.min())
    # A palette of its own per texture makes the planes of a scene tell apart.
    tint = rng.uniform(0.35, 1.0, 3)
    canvas = (img * tint * 255).astype(np.uint8).copy()
    big = min(rows, cols)
    num_shapes = int(rows * cols * shape_density)
    radii = np.exp(rng.uniform(np.log(3), np.log(big / 10), num_shapes))
    order = np.argsort(-radii)  # large first, so small shapes stay visible on top
    for radius in radii[order]:
        centre = (int(rng.integers(0, cols)), int(rng.integers(0, rows)))
        colour = tuple(int(c) for c in rng.integers(0, 256, 3) * (0.5 + 0.5 * tint))
        if rng.random() < 0.5:
            axes = (int(radius), int(max(2, radius * rng.uniform(0.3, 1.0))))
            cv2.ellipse(canvas, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
        else:
            n = int(rng.integers(3, 7))
            angles = np.sort(rng.uniform(0, 2 * np.pi, n))
            r = radius * rng.uniform(0.5, 1.0, n)
            pts = np.stack([centre[0] + r * np.cos(angles), centre[1] + r * np.sin(angles)], 1)
            cv2.fillPoly(canvas, [pts.round().astype(np.int32)], colour, cv2.LINE_AA)
    out = cv2.GaussianBlur(canvas.astype(np.float32) / 255.0, (0, 0), 1.0)
    return np.clip(out, 0.0, 1.0)


def look_at(
    center: np.ndarray,
    target: np.ndarray,
    up: np.ndarray | Callable[[np.ndarray], np.ndarray] = (0.0, 0.0, 1.0),
    roll: float = 0.0,
) -> np.ndarray:
    """cam_from_world (3, 4) of a camera at ``center`` whose optical axis (+z) hits ``target``.

    The one look-at of the lab (renderer, synthetic scenes, hand-eye scenes).  Camera
    axes follow COLMAP: x right, y down, z forward.  x = z x up, so that y points away
    from ``up`` as far as the viewing direction allows; ``up`` is a vector (3,), or a
    rule giving one from the unit viewing direction z (the synthetic scenes' rules pick
    a world axis by z).  ``roll`` (rad) then turns the camera about its optical axis:
    x' = cos(roll) x - sin(roll) y, y' = sin(roll) x + cos(roll) y.
    """
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up(z) if callable(up) else np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("viewing direction parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    # Elementwise, not as a matrix product: the scenes' seeded poses were made this way, to the bit.
    R = np.stack([c * x - s * y, s * x + c * y, z])
    return np.hstack([R, (-R @ center)[:, None]])


def cast_rays(
    planes: list[TexturedPlane], origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest plane hit by each ray.

    Returns ``depth`` (ray parameter t, inf where nothing is hit), ``plane_index``
    (-1 where nothing is hit) and ``ab`` (n, 2) plane coordinates of the hit.
    """
    n = directions.shape[0]
    origins = np.broadcast_to(origins, (n, 3))
    depth = np.full(n, np.inf)
    index = np.full(n, -1, np.int64)
    ab = np.zeros((n, 2))
    for k, plane in enumerate(planes):
        normal = plane.normal
        denom = directions @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((plane.origin - origins) @ normal) / denom
        hit = np.isfinite(t) & (t > 1e-9) & (t < depth)
        if not hit.any():
            continue
        points = origins[hit] + t[hit, None] * directions[hit]
        a = (points - plane.origin) @ plane.u_axis
        b = (points - plane.origin) @ plane.v_axis
        inside = (a >= 0) & (a <= plane.size[0]) & (b >= 0) & (b <= plane.size[1])
        rows = np.flatnonzero(hit)[inside]
        depth[rows] = t[rows]
        index[rows] = k
        ab[rows] = np.stack([a[inside], b[inside]], 1)
    return depth, index, ab


def sample_texture(plane: TexturedPlane, ab: np.ndarray) -> np.ndarray:
    """Bilinear texture colour (n, 3) at plane coordinates ``ab`` (n, 2)."""
    tex = plane.texture
    rows, cols = tex.shape[:2]
    # Texel (i, j) covers [j, j+1) x [i, i+1) in texel units, like COLMAP pixels.
    x = ab[:, 0] / plane.size[0] * cols - 0.5
    y = ab[:, 1] / plane.size[1] * rows - 0.5
    x = np.clip(x, 0, cols - 1.000001)
    y = np.clip(y, 0, rows - 1.000001)
    j, i = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - j)[:, None], (y - i)[:, None]
    return (
        tex[i, j] * (1 - fx) * (1 - fy) + tex[i, j + 1] * fx * (1 - fy)
        + tex[i + 1, j] * (1 - fx) * fy + tex[i + 1, j + 1] * fx * fy
    )


def pixel_rays(K: np.ndarray, cam_from_world: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World ray origin (3,) and unit directions (n, 3) through ``pixels`` (n, 2)."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    homogeneous = np.hstack([pixels, np.ones((len(pixels), 1))])
    directions = np.linalg.solve(K, homogeneous.T).T @ R  # rows of R^T K^-1 x
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return -R.T @ t, directions


def render(
    planes: list[TexturedPlane],
    K: np.ndarray,
    cam_from_world: np.ndarray,
    width: int,
    height: int,
    *,
    supersample: int = 3,
    background: float = 0.5,
) -> tuple[np.ndarray, float]:
    """An 8-bit RGB image (height, width, 3) and the fraction of pixels that see a plane.

    Each pixel averages ``supersample**2`` rays spread over its square, a box filter
    that keeps texture edges from aliasing differently in each view.
    """
    offsets = (np.arange(supersample) + 0.5) / supersample
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    image = np.zeros((height * width, 3))
    covered = np.zeros(height * width)
    for dy in offsets:
        for dx in offsets:
            pixels = np.stack([cols.ravel() + dx, rows.ravel() + dy], 1)
            origin, directions = pixel_rays(K, cam_from_world, pixels)
            _, index, ab = cast_rays(planes, origin, directions)
            colour = np.full((len(pixels), 3), background)
            for k, plane in enumerate(planes):
                mask = index == k
                if mask.any():
                    colour[mask] = sample_texture(plane, ab[mask])
            image += colour
            covered += index >= 0
    image /= supersample**2
    rgb = np.clip(np.round(image * 255), 0, 255).astype(np.uint8).reshape(height, width, 3)
    return rgb, float(covered.mean() / supersample**2)


def box_planes(
    lower, upper, *, first_seed: int, texels_per_unit: float,
    shape_density: float = DEFAULT_SHAPE_DENSITY,
) -> list[TexturedPlane]:
    """The faces of the axis-aligned box ``[lower, upper]`` but the bottom (it stands on
    something), normals outward, one texture each."""
    (x0, y0, z0), (x1, y1, z1) = np.asarray(lower, float), np.asarray(upper, float)
    dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
    faces = [
        ((x0, y0, z1), (1, 0, 0), (0, 1, 0), (dx, dy)),  # top, normal +z
        ((x1, y0, z0), (0, 1, 0), (0, 0, 1), (dy, dz)),  # normal +x
        ((x0, y1, z0), (0, 0, 1), (1, 0, 0), (dz, dx)),  # normal +y
        ((x0, y0, z0), (0, 0, 1), (0, 1, 0), (dz, dy)),  # normal -x
        ((x0, y0, z0), (1, 0, 0), (0, 0, 1), (dx, dz)),  # normal -y
    ]
    return [
        make_plane(
            o, u, v, s, texture_seed=first_seed + k, texels_per_unit=texels_per_unit, shape_density=shape_density
        )
        for k, (o, u, v, s) in enumerate(faces)
    ]
