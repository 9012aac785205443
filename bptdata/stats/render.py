"""A small software renderer: mesh thumbnails as PNG with numpy and Pillow (no OpenGL).

Flat-shaded triangles in painter's order (far faces drawn first), orthographic or perspective,
supersampled for smooth edges. Meshes too dense for per-face polygons are splatted point by point
into a z-buffer instead, which looks the same once faces are about a pixel wide.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

#: above this many faces a thumbnail splats points into a z-buffer instead of drawing polygons
SPLAT_FACES = 60_000
_LIGHT = np.array([0.35, 0.55, 1.0]) / np.linalg.norm([0.35, 0.55, 1.0])


def view_matrix(azim: float, elev: float) -> np.ndarray:
    """(3, 3) rotation: turn ``azim`` degrees about +y, then tilt ``elev`` degrees about +x."""
    a, e = np.radians(azim), np.radians(elev)
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return rx @ ry


def project(
    vertices: np.ndarray, size: int, azim: float, elev: float, perspective: bool
) -> np.ndarray:
    """Screen coordinates of vertices (V, 3): (V, 3) float of pixel x, pixel y, depth (+ near).

    The mesh is centred and scaled so its bounding sphere fills 90% of a ``size`` square.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    v = v - centre
    radius = float(np.linalg.norm(v, axis=1).max()) or 1.0
    v = (v / radius) @ view_matrix(azim, elev).T  # inside the unit sphere, +z toward the viewer
    if perspective:
        dist = 3.0
        scale = (dist - 1.0) / (dist - v[:, 2])  # the nearest point keeps its size
        xy = v[:, :2] * scale[:, None]
    else:
        xy = v[:, :2]
    half = size / 2
    px = half + xy[:, 0] * half * 0.9
    py = half - xy[:, 1] * half * 0.9
    return np.stack([px, py, v[:, 2]], axis=1)


def face_shades(screen_tri: np.ndarray, world_tri: np.ndarray) -> np.ndarray:
    """Lambert brightness in [0.25, 1] of each face (F, 3, 3), two-sided."""
    n = np.cross(world_tri[:, 1] - world_tri[:, 0], world_tri[:, 2] - world_tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(norm > 0, norm, 1)
    return 0.25 + 0.75 * np.abs(n @ _LIGHT)


def render_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    size: int = 192,
    *,
    azim: float = 35.0,
    elev: float = 25.0,
    perspective: bool = False,
    color: tuple[int, int, int] = (120, 150, 200),
    background: tuple[int, int, int] = (255, 255, 255),
    supersample: int = 2,
    edges: bool = True,
) -> Image.Image:
    """A flat-shaded thumbnail of a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) number
        Coordinates in any units (quantized is fine); +y is up.
    faces : (F, 3) int
        Triangles.
    size : int
        Width and height of the image in pixels.
    azim, elev : float
        View direction in degrees (turn about the up axis, then tilt toward it).
    perspective : bool
        Perspective projection (camera 3 radii from the centre) instead of orthographic.
    color, background : RGB
        Base colour of the surface and of the image.
    supersample : int
        Render at this many times the size and downsample (anti-aliasing).
    edges : bool
        Outline each triangle a little darker, so a curator sees the tessellation.

    Returns
    -------
    PIL.Image.Image, RGB, ``size`` x ``size``.
    """
    big = size * supersample
    img = Image.new("RGB", (big, big), background)
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        return img.resize((size, size))
    scr = project(v, big, azim, elev, perspective)
    rot = v @ view_matrix(azim, elev).T
    shade = face_shades(scr[f], rot[f])
    base = np.asarray(color, dtype=np.float64)
    fill = np.clip(base[None, :] * shade[:, None] + 40 * shade[:, None] ** 8, 0, 255)
    if len(f) > SPLAT_FACES:
        _splat(img, scr, f, fill)
    else:
        draw = ImageDraw.Draw(img)
        depth = scr[f][:, :, 2].mean(axis=1)
        order = np.argsort(depth, kind="stable")  # far (small z) first
        tri = scr[f][order][:, :, :2].tolist()
        fills = fill[order].astype(np.uint8).tolist()
        outline_on = edges and len(f) <= 20_000
        outs = (fill[order] * 0.72).astype(np.uint8).tolist() if outline_on else None
        for k, t in enumerate(tri):
            pts = [tuple(p) for p in t]
            if outs is None:
                draw.polygon(pts, fill=tuple(fills[k]))
            else:
                draw.polygon(pts, fill=tuple(fills[k]), outline=tuple(outs[k]))
    return img.resize((size, size), Image.LANCZOS)


def _splat(img: Image.Image, scr: np.ndarray, f: np.ndarray, fill: np.ndarray) -> None:
    """Draw each face as its corners and centroid into a z-buffer (vectorized)."""
    w, h = img.size
    tri = scr[f]  # (F, 3, 3)
    pts = np.concatenate([tri, tri.mean(axis=1, keepdims=True)], axis=1).reshape(-1, 3)
    col = np.repeat(fill, 4, axis=0)
    x = np.clip(np.round(pts[:, 0]).astype(np.int64), 0, w - 1)
    y = np.clip(np.round(pts[:, 1]).astype(np.int64), 0, h - 1)
    pix = y * w + x
    order = np.lexsort((-pts[:, 2], pix))  # per pixel, nearest first
    pix, col = pix[order], col[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    buf = np.asarray(img).copy().reshape(-1, 3)
    buf[pix[first]] = col[first].astype(np.uint8)
    # grow each splat to 3x3 pixels where the background still shows
    grid = buf.reshape(h, w, 3)
    covered = np.zeros((h, w), dtype=bool)
    covered.reshape(-1)[pix[first]] = True
    out = grid.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dx == 0 and dy == 0:
                continue
            src = np.roll(np.roll(covered, dy, 0), dx, 1)
            hole = src & ~covered
            out[hole] = np.roll(np.roll(grid, dy, 0), dx, 1)[hole]
    img.paste(Image.fromarray(out))


def save_thumbnail(vertices: np.ndarray, faces: np.ndarray, path, size: int = 192, **kw) -> None:
    """:func:`render_mesh` written to ``path`` as PNG."""
    render_mesh(vertices, faces, size, **kw).save(path, format="PNG", optimize=True)
