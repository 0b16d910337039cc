"""Procedural textured demo meshes (OBJ + MTL + PNG), for demos and tests without real scans.

Every shape is built from charts: pieces of surface with a low-distortion 2D parameterisation
in scene units (a box face, the unrolled side of a cylinder, a cube-map patch of a sphere). The
charts are packed into one square texture at a uniform texel density, so each piece of surface
gets its own texture region and no UV triangle is stretched or degenerate. Normals are
analytic (smooth surfaces stay smooth across chart seams; box edges stay sharp).

Textures are busy on purpose: multi-scale coloured noise under shapes, lines, blobs, checker
and text-like patches, so corner and blob detectors (ALIKED, SIFT) find hundreds of repeatable
keypoints and no large area is flat.

Everything is deterministic given the ``numpy.random.Generator`` (or the seed).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from io import BytesIO, StringIO
from pathlib import Path

import cv2
import numpy as np
import trimesh
from PIL import Image

from synth.outputs import OutputPathError

#: ``texture(rng, size)`` -> ``size x size x 3`` uint8 texture atlas of one object.
TextureSource = Callable[[np.random.Generator, int], np.ndarray]

#: Shape kinds written by :func:`write_demo_meshes`, in rotation; also the category names.
KINDS = ("box", "sphere", "cylinder", "torus", "capsule", "mug")
TEXTURE_SIZE = 512
_MTL_NAME = "material_0"


# --------------------------------------------------------------------------------------------
# Texture
# --------------------------------------------------------------------------------------------


def procedural_texture(rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """A busy, image-like RGB texture: ``size x size x 3`` uint8.

    Layers: multi-scale coloured noise; groups of filled shapes (circles, ellipses, rotated
    rectangles, polygons) filled with noise, stripes or tinted colour; lines and polylines;
    dark and bright blobs; checkerboard and text-like patches; a light grain.
    """
    s = size / 512.0  # counts and sizes are tuned at 512 px
    img = _noise(rng, size, octaves=(4, 8, 16, 32, 64), contrast=1.0)
    for _ in range(4):
        img = _shape_group(rng, img, n=max(3, int(18 * s * s)), scale=s)
    img = _lines(rng, img, n=max(4, int(30 * s * s)), scale=s)
    img = _checkers(rng, img, n=max(2, int(7 * s * s)), scale=s)
    img = _text(rng, img, n=max(2, int(12 * s * s)), scale=s)
    img = _blobs(rng, img, n=max(8, int(90 * s * s)), scale=s)
    grain = cv2.GaussianBlur(rng.normal(0.0, 9.0, (size, size, 1)).astype(np.float32), (0, 0), 0.8)
    out = img.astype(np.float32) + grain.reshape(size, size, 1)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _noise(rng: np.random.Generator, size: int, octaves, contrast: float) -> np.ndarray:
    """Multi-scale coloured noise: ``size x size x 3`` uint8.

    Random grids of ``octaves`` cells (coarse ones weigh more) are summed up a pyramid at the
    finest grid's resolution, colour-mixed there and bicubically upsampled once: resizing is
    linear, so this equals mixing at full size, at a fraction of the cost.
    """
    acc = None
    for i, cells in enumerate(sorted(octaves)):
        grid = rng.random((cells, cells, 3)).astype(np.float32) * np.float32(0.75**i)
        if acc is not None:
            grid += cv2.resize(acc, (cells, cells), interpolation=cv2.INTER_CUBIC)
        acc = grid
    acc -= acc.reshape(-1, 3).mean(axis=0)
    acc /= acc.std() + 1e-6
    mix = rng.normal(0.0, 1.0, (3, 3)) + np.eye(3)
    mix /= np.sqrt((mix**2).sum(axis=1, keepdims=True)) + 1e-6
    base = rng.uniform(60, 190, 3)
    rgb = cv2.transform(acc, (55.0 * contrast * mix).astype(np.float32)) + base.astype(np.float32)
    up = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_CUBIC)
    return np.clip(up, 0, 255).astype(np.uint8)


def _color(rng: np.random.Generator) -> tuple[int, int, int]:
    # Saturated or very dark/bright colours contrast with the mid-grey noise.
    c = rng.integers(0, 256, 3)
    if rng.random() < 0.5:
        c[rng.integers(0, 3)] = rng.choice([0, 255])
    return tuple(int(x) for x in c)


def _fill_source(rng: np.random.Generator, size: int, scale: float) -> np.ndarray:
    """What a shape group is filled with (never a flat colour)."""
    kind = rng.integers(0, 3)
    if kind == 0:
        return _noise(rng, size, octaves=(16, 48, 96), contrast=1.6)
    if kind == 1:  # stripes at a random angle
        period = rng.uniform(6, 18) * scale
        angle = rng.uniform(0, np.pi)
        y, x = np.mgrid[0:size, 0:size].astype(np.float32)
        phase = (x * np.cos(angle) + y * np.sin(angle)) * (2 * np.pi / period)
        w = (np.sin(phase) > 0).astype(np.float32)[..., None]
        a, b = np.array(_color(rng), np.float32), np.array(_color(rng), np.float32)
        return (w * a + (1 - w) * b).astype(np.uint8)
    tint = np.array(_color(rng), np.float32)
    n = _noise(rng, size, octaves=(32, 96), contrast=0.6).astype(np.float32)
    return np.clip(0.6 * tint + 0.4 * n, 0, 255).astype(np.uint8)


def _shape_group(rng: np.random.Generator, img: np.ndarray, n: int, scale: float) -> np.ndarray:
    size = img.shape[0]
    mask = np.zeros((size, size), np.uint8)
    outline = img.copy()
    for _ in range(n):
        cx, cy = (int(v) for v in rng.integers(0, size, 2))
        r = int(rng.uniform(8, 45) * scale)
        kind = rng.integers(0, 4)
        if kind == 0:
            pts = [cv2.ellipse2Poly((cx, cy), (r, r), 0, 0, 360, 10)]
        elif kind == 1:
            axes = (r, max(3, int(r * rng.uniform(0.3, 0.9))))
            pts = [cv2.ellipse2Poly((cx, cy), axes, int(rng.integers(0, 180)), 0, 360, 10)]
        elif kind == 2:
            box = ((cx, cy), (2.0 * r, 2.0 * r * rng.uniform(0.3, 1.0)), rng.uniform(0, 180))
            pts = [cv2.boxPoints(box).astype(np.int32)]
        else:
            k = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = r * rng.uniform(0.4, 1.0, k)
            pts = [np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)]
        cv2.fillPoly(mask, pts, 255, cv2.LINE_AA)
        if rng.random() < 0.5:  # dark or bright outlines add strong corners
            thick = max(1, int(rng.integers(1, 4) * scale))
            cv2.polylines(outline, pts, True, _color(rng), thick, cv2.LINE_AA)
    fill = _fill_source(rng, size, scale)
    alpha = (mask.astype(np.float32) / 255.0)[..., None] * rng.uniform(0.75, 1.0)
    out = outline.astype(np.float32) * (1 - alpha) + fill.astype(np.float32) * alpha
    return out.astype(np.uint8)


def _lines(rng: np.random.Generator, img: np.ndarray, n: int, scale: float) -> np.ndarray:
    size = img.shape[0]
    for _ in range(n):
        k = int(rng.integers(2, 5))
        start = rng.uniform(0, size, 2)
        steps = rng.normal(0, 60 * scale, (k - 1, 2))
        pts = np.vstack([start, start + np.cumsum(steps, axis=0)]).astype(np.int32)
        thick = max(1, int(rng.integers(1, 5) * scale))
        cv2.polylines(img, [pts], False, _color(rng), thick, cv2.LINE_AA)
    return img


def _checkers(rng: np.random.Generator, img: np.ndarray, n: int, scale: float) -> np.ndarray:
    size = img.shape[0]
    for _ in range(n):
        cell = max(3, int(rng.integers(5, 14) * scale))
        cols, rows = (int(v) for v in rng.integers(3, 8, 2))
        w, h = cols * cell, rows * cell
        x0, y0 = int(rng.integers(0, size - w)), int(rng.integers(0, size - h))
        yy, xx = np.mgrid[0:h, 0:w]
        on = ((yy // cell + xx // cell) % 2 == 0)[..., None]
        a, b = np.array(_color(rng)), np.array(_color(rng))
        img[y0 : y0 + h, x0 : x0 + w] = np.where(on, a, b).astype(np.uint8)
    return img


_GLYPHS = np.array(list("ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#%&@+=<>"))
_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)


def _text(rng: np.random.Generator, img: np.ndarray, n: int, scale: float) -> np.ndarray:
    """Label-like patches: a plain panel with a few lines of random glyphs."""
    size = img.shape[0]
    for _ in range(n):
        font = _FONTS[int(rng.integers(0, len(_FONTS)))]
        font_scale = rng.uniform(0.35, 0.9) * scale
        lines = int(rng.integers(1, 4))
        strings = ["".join(rng.choice(_GLYPHS, int(rng.integers(3, 9)))) for _ in range(lines)]
        (tw, th), base = cv2.getTextSize(max(strings, key=len), font, font_scale, 1)
        line_h = th + base + 2
        w, h = tw + 6, line_h * lines + 4
        if w >= size or h >= size:
            continue
        x0, y0 = int(rng.integers(0, size - w)), int(rng.integers(0, size - h))
        bg, fg = _color(rng), _color(rng)
        if sum(abs(a - b) for a, b in zip(bg, fg)) < 200:  # keep the glyphs legible
            fg = tuple(255 - c for c in bg)
        cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), bg, -1)
        thick = 1 if font_scale < 0.6 else 2
        for i, text in enumerate(strings):
            org = (x0 + 3, y0 + 2 + th + i * line_h)
            cv2.putText(img, text, org, font, font_scale, fg, thick, cv2.LINE_AA)
    return img


def _blobs(rng: np.random.Generator, img: np.ndarray, n: int, scale: float) -> np.ndarray:
    """Soft dark and bright spots (DoG-detector food)."""
    size = img.shape[0]
    layer = np.zeros((size, size), np.float32)
    for _ in range(n):
        cx, cy = (int(v) for v in rng.integers(0, size, 2))
        r = max(2, int(rng.uniform(2, 7) * scale))
        cv2.circle(layer, (cx, cy), r, float(rng.choice([-1.0, 1.0])), -1, cv2.LINE_AA)
    layer = cv2.GaussianBlur(layer, (0, 0), 1.5 * scale)
    out = img.astype(np.float32) + 110.0 * layer[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Charts and UV packing
# --------------------------------------------------------------------------------------------


@dataclass
class _Chart:
    """A piece of surface: vertices (V x 3), unit normals (V x 3), faces (F x 3, outward
    counter-clockwise), and a 2D parameterisation ``param`` (V x 2) in scene units."""

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    param: np.ndarray


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Triangles of an (nu x nv) vertex grid indexed ``i * nv + j`` (F x 3)."""
    i, j = np.mgrid[0 : nu - 1, 0 : nv - 1]
    i, j = i.ravel(), j.ravel()
    a, b, c, d = i * nv + j, (i + 1) * nv + j, (i + 1) * nv + j + 1, i * nv + j + 1
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _orient(chart: _Chart) -> _Chart:
    """Flip faces whose winding disagrees with the vertex normals (so all face outward)."""
    tri = chart.vertices[chart.faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = (fn * chart.normals[chart.faces].sum(axis=1)).sum(axis=1) < 0
    chart.faces[flip] = chart.faces[flip][:, ::-1]
    return chart


def _pack(charts: list[_Chart], margin: float = 0.01) -> list[np.ndarray]:
    """UVs (V x 2 in [0, 1]) per chart: shelf packing at one texel density, with gutters.

    Several row widths are tried and the squarest layout is kept; everything is then scaled
    into the unit square, so each chart gets its own region of the texture.
    """
    lo = [c.param.min(axis=0) for c in charts]
    sizes = np.array([c.param.max(axis=0) - lo_i for c, lo_i in zip(charts, lo)])
    gutter = 0.03 * math.sqrt(float((sizes[:, 0] * sizes[:, 1]).sum()))
    padded = sizes + gutter
    order = sorted(range(len(charts)), key=lambda i: (-padded[i, 1], i))
    best = None
    widest, total = float(padded[:, 0].max()), float(padded[:, 0].sum())
    for row_width in np.linspace(widest, total, 24):
        corners = np.zeros((len(charts), 2))
        x = y = row_h = width = 0.0
        for i in order:
            if x > 0 and x + padded[i, 0] > row_width + 1e-9:
                x, y, row_h = 0.0, y + row_h, 0.0
            corners[i] = (x, y)
            x += padded[i, 0]
            row_h = max(row_h, padded[i, 1])
            width = max(width, x)
        side = max(width, y + row_h)
        if best is None or side < best[0] - 1e-12:
            best = (side, corners)
    side, corners = best
    s = (1.0 - 2 * margin) / side
    return [
        (c.param - lo_i + corner + gutter / 2) * s + margin
        for c, lo_i, corner in zip(charts, lo, corners)
    ]


def _assemble(charts: list[_Chart], texture: np.ndarray) -> trimesh.Trimesh:
    """One textured Trimesh from the charts (each chart keeps its own vertices)."""
    charts = [_orient(c) for c in charts]
    uvs = _pack(charts)
    offsets = np.cumsum([0] + [len(c.vertices) for c in charts])
    vertices = np.concatenate([c.vertices for c in charts])
    normals = np.concatenate([c.normals for c in charts])
    faces = np.concatenate([c.faces + o for c, o in zip(charts, offsets)])
    material = trimesh.visual.material.SimpleMaterial(
        image=Image.fromarray(texture), diffuse=[255, 255, 255, 255], name=_MTL_NAME
    )
    visual = trimesh.visual.TextureVisuals(uv=np.concatenate(uvs), material=material)
    mesh = trimesh.Trimesh(vertices, faces, visual=visual, process=False, validate=False)
    mesh.vertex_normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    return mesh


def _revolve(
    profile_r: np.ndarray,
    profile_z: np.ndarray,
    normal_r: np.ndarray,
    normal_z: np.ndarray,
    n_theta: int,
    param_v: np.ndarray,
    unroll_radius: float | None = None,
    max_pieces: int = 8,
) -> list[_Chart]:
    """Surface of revolution about z, cut into charts along theta.

    ``profile_*``/``normal_*``: (n,) radius, height and normal components along the profile;
    ``param_v``: (n,) arc length along the profile. Theta is unrolled at ``unroll_radius``
    (default: the mean profile radius; exact for a cylinder). The strip is cut into roughly
    square pieces, which pack into a square texture with little waste; each cut duplicates
    the vertices on it (analytic normals keep the shading continuous).
    """
    if unroll_radius is None:
        unroll_radius = float(np.mean(profile_r))
    length = 2 * np.pi * unroll_radius
    height = float(np.ptp(param_v))
    pieces = max(1, min(n_theta, max_pieces, int(round(length / max(height, 1e-9)))))
    bounds = np.linspace(0, n_theta, pieces + 1).round().astype(int)
    charts = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        theta = np.arange(a, b + 1) * (2 * np.pi / n_theta)
        t, k = np.meshgrid(theta, np.arange(len(profile_r)), indexing="ij")
        r, z = profile_r[k], profile_z[k]
        vertices = np.stack([r * np.cos(t), r * np.sin(t), z], -1).reshape(-1, 3)
        nr, nz = normal_r[k], normal_z[k]
        normals = np.stack([nr * np.cos(t), nr * np.sin(t), nz], -1).reshape(-1, 3)
        param = np.stack([t * unroll_radius, param_v[k]], -1).reshape(-1, 2)
        faces = _grid_faces(len(theta), len(profile_r))
        charts.append(_Chart(vertices, normals, faces, param))
    return charts


def _polar_cap(n_theta: int, rings: int, point, param_radius) -> _Chart:
    """A disc-like patch around a pole, without degenerate triangles or a UV seam.

    ``point(s, theta)`` maps (n,) ring fractions s in [0, 1] (0: the pole) and angles to
    ``(positions n x 3, unit normals n x 3)``; ``param_radius(s)`` is the chart radius of ring
    s, so the chart is a polar (azimuthal) map. The pole is one vertex inside a triangle fan.
    """
    s = np.arange(1, rings + 1) / rings
    theta = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    pos0, nrm0 = point(np.zeros(1), np.zeros(1))
    ss, tt = np.meshgrid(s, theta, indexing="ij")
    pos, nrm = point(ss.ravel(), tt.ravel())
    vertices = np.concatenate([pos0, pos])
    normals = np.concatenate([nrm0, nrm])
    rho = param_radius(ss.ravel())
    param = np.concatenate(
        [[[0.0, 0.0]], np.stack([rho * np.cos(tt.ravel()), rho * np.sin(tt.ravel())], 1)]
    )

    def ring(i: int, j: np.ndarray) -> np.ndarray:  # vertex index on ring i at angle step j
        return 1 + i * n_theta + (j % n_theta)

    j = np.arange(n_theta)
    fan = np.stack([np.zeros(n_theta, np.int64), ring(0, j), ring(0, j + 1)], 1)
    quads = []
    for i in range(rings - 1):
        a, b, c, d = ring(i, j), ring(i + 1, j), ring(i + 1, j + 1), ring(i, j + 1)
        quads += [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    faces = np.concatenate([fan] + quads).astype(np.int64)
    return _Chart(vertices, normals, faces, param)


def _disc(radius: float, z: float, up: bool, n_theta: int) -> _Chart:
    """Flat disc at height z, normal +z if ``up``; its chart is its true plane coordinates."""
    sign = 1.0 if up else -1.0

    def point(s, t):
        p = np.stack([radius * s * np.cos(t), radius * s * np.sin(t), np.full_like(s, z)], 1)
        return p, np.tile([0.0, 0.0, sign], (len(s), 1))

    return _polar_cap(n_theta, 6, point, lambda s: radius * s)


# --------------------------------------------------------------------------------------------
# Shapes
# --------------------------------------------------------------------------------------------


def textured_box(
    rng: np.random.Generator,
    extents: tuple[float, float, float] = (1.0, 0.7, 0.5),
    texture_size: int = TEXTURE_SIZE,
    texture: TextureSource = procedural_texture,
) -> trimesh.Trimesh:
    """A box with side lengths ``extents`` (scene units), centred at the origin; each of the six
    faces is its own undistorted texture region; sharp edges (per-face normals)."""
    half = np.asarray(extents, np.float64) / 2.0
    charts = []
    n = 3  # vertices per side: a light tessellation keeps per-vertex data well sampled
    for axis in range(3):
        u_ax, v_ax = [a for a in range(3) if a != axis]
        for sign in (-1.0, 1.0):
            u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
            p = np.zeros((n * n, 3))
            p[:, axis] = sign * half[axis]
            p[:, u_ax] = u.ravel() * half[u_ax]
            p[:, v_ax] = v.ravel() * half[v_ax]
            normal = np.zeros(3)
            normal[axis] = sign
            param = np.stack([p[:, u_ax] * sign, p[:, v_ax]], 1)  # sign: not mirrored
            charts.append(_Chart(p, np.tile(normal, (len(p), 1)), _grid_faces(n, n), param))
    return _assemble(charts, texture(rng, texture_size))


def textured_icosphere(
    rng: np.random.Generator,
    subdivisions: int = 3,
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0),
    texture_size: int = TEXTURE_SIZE,
    texture: TextureSource = procedural_texture,
) -> trimesh.Trimesh:
    """An icosphere scaled to an ellipsoid with semi-axes ``axes``, cube-map charted: faces are
    grouped by the dominant axis of their normal and projected orthographically onto that
    axis' plane (injective on each group; area distortion at most 1/cos(54.7 deg) = 1.7)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    a = np.asarray(axes, np.float64)
    unit = np.asarray(sphere.vertices, np.float64)
    vertices_all = unit * a
    normals_all = unit / a
    normals_all /= np.linalg.norm(normals_all, axis=1, keepdims=True)
    faces_all = np.asarray(sphere.faces, np.int64)
    centroid_n = normals_all[faces_all].mean(axis=1)
    dominant = np.argmax(np.abs(centroid_n), axis=1)
    positive = centroid_n[np.arange(len(faces_all)), dominant] > 0
    charts = []
    for axis in range(3):
        u_ax, v_ax = [k for k in range(3) if k != axis]
        for pos in (False, True):
            sel = faces_all[(dominant == axis) & (positive == pos)]
            used, local = np.unique(sel, return_inverse=True)
            v = vertices_all[used]
            sign = 1.0 if pos else -1.0
            param = np.stack([v[:, u_ax] * sign, v[:, v_ax]], 1)
            charts.append(_Chart(v, normals_all[used], local.reshape(-1, 3), param))
    return _assemble(charts, texture(rng, texture_size))


def textured_cylinder(
    rng: np.random.Generator,
    radius: float = 0.5,
    height: float = 1.0,
    segments: int = 64,
    texture_size: int = TEXTURE_SIZE,
    texture: TextureSource = procedural_texture,
) -> trimesh.Trimesh:
    """A closed cylinder along z, centred: the side unrolled exactly, two disc caps."""
    zs = np.linspace(-height / 2, height / 2, 5)
    charts = [
        *_revolve(np.full(5, radius), zs, np.ones(5), np.zeros(5), segments, zs),
        _disc(radius, height / 2, True, segments),
        _disc(radius, -height / 2, False, segments),
    ]
    return _assemble(charts, texture(rng, texture_size))


def textured_torus(
    rng: np.random.Generator,
    major: float = 1.0,
    minor: float = 0.35,
    segments: tuple[int, int] = (64, 32),
    texture_size: int = TEXTURE_SIZE,
    texture: TextureSource = procedural_texture,
) -> trimesh.Trimesh:
    """A torus around z: charts (theta * major, phi * minor); length distortion is
    (major + minor cos phi) / major, i.e. within +-35 % for the default radii."""
    n_theta, n_phi = segments
    phi = np.linspace(0.0, 2 * np.pi, n_phi + 1)
    r = major + minor * np.cos(phi)
    z = minor * np.sin(phi)
    charts = _revolve(r, z, np.cos(phi), np.sin(phi), n_theta, phi * minor, unroll_radius=major)
    return _assemble(charts, texture(rng, texture_size))


def _hemisphere(radius: float, z0: float, up: bool, n_theta: int) -> _Chart:
    """Half sphere capping z0 (above if ``up``); azimuthal equidistant chart (no radial
    stretch; tangential stretch at most pi/2 at the rim)."""
    sign = 1.0 if up else -1.0

    def point(s, t):
        polar = s * (np.pi / 2)  # angle from the pole
        n = np.stack(
            [np.sin(polar) * np.cos(t), np.sin(polar) * np.sin(t), sign * np.cos(polar)], 1
        )
        return n * radius + [0.0, 0.0, z0], n

    return _polar_cap(n_theta, 12, point, lambda s: radius * s * np.pi / 2)


def textured_capsule(
    rng: np.random.Generator,
    radius: float = 0.4,
    height: float = 1.0,
    segments: int = 48,
    texture_size: int = TEXTURE_SIZE,
    texture: TextureSource = procedural_texture,
) -> trimesh.Trimesh:
    """A capsule along z: cylinder of length ``height`` with hemispherical ends."""
    zs = np.linspace(-height / 2, height / 2, 5)
    charts = [
        *_revolve(np.full(5, radius), zs, np.ones(5), np.zeros(5), segments, zs),
        _hemisphere(radius, height / 2, True, segments),
        _hemisphere(radius, -height / 2, False, segments),
    ]
    return _assemble(charts, texture(rng, texture_size))


def textured_mug(
    rng: np.random.Generator,
    radius: float = 0.4,
    height: float = 1.0,
    wall: float = 0.04,
    segments: int = 64,
    texture_size: int = TEXTURE_SIZE,
    texture: TextureSource = procedural_texture,
) -> trimesh.Trimesh:
    """An open mug: outer and inner walls, rim, inner and outer bottom, and a handle (a bent
    tube whose ends are buried in the wall, between its two surfaces)."""
    h0, h1 = -height / 2, height / 2
    zs = np.linspace(h0, h1, 5)
    zin = np.linspace(h0 + wall, h1, 5)
    r_in = radius - wall
    rim = np.linspace(r_in, radius, 3)
    charts = [
        *_revolve(np.full(5, radius), zs, np.ones(5), np.zeros(5), segments, zs),
        *_revolve(np.full(5, r_in), zin, -np.ones(5), np.zeros(5), segments, zin),
        # The rim, unrolled in strips: an annulus chart would waste its hole's texture.
        *_revolve(rim, np.full(3, h1), np.zeros(3), np.ones(3), segments, rim, (r_in + radius) / 2),
        _disc(radius, h0, False, segments),
        _disc(r_in, h0 + wall, True, segments),
    ]
    # Handle: tube of radius `tube` along an arc in the xz plane, ends inside the wall.
    arc, tube, end = 0.28 * height, 0.05 * height, np.radians(80.0)
    cx = radius - wall / 2 - arc * np.cos(end)
    n_beta, n_phi = 24, 16
    beta = np.linspace(-end, end, n_beta)
    phi = np.linspace(0.0, 2 * np.pi, n_phi + 1)
    b, f = np.meshgrid(beta, phi, indexing="ij")
    spine = np.stack([cx + arc * np.cos(b), np.zeros_like(b), arc * np.sin(b)], -1)
    radial = np.stack([np.cos(b), np.zeros_like(b), np.sin(b)], -1)
    normals = radial * np.cos(f)[..., None] + np.array([0.0, 1.0, 0.0]) * np.sin(f)[..., None]
    vertices = spine + tube * normals
    param = np.stack([b * arc, f * tube], -1)
    charts.append(
        _Chart(
            vertices.reshape(-1, 3),
            normals.reshape(-1, 3),
            _grid_faces(n_beta, n_phi + 1),
            param.reshape(-1, 2),
        )
    )
    return _assemble(charts, texture(rng, texture_size))


def demo_mesh(
    kind: str, rng: np.random.Generator, texture: TextureSource = procedural_texture
) -> trimesh.Trimesh:
    """A shape of ``kind`` (one of :data:`KINDS`) with random proportions and texture."""
    t = {"texture": texture}
    if kind == "box":
        return textured_box(rng, tuple(rng.uniform(0.45, 1.0, 3)), **t)
    if kind == "sphere":
        return textured_icosphere(rng, 3, tuple(rng.uniform(0.75, 1.0, 3)), **t)
    if kind == "cylinder":
        return textured_cylinder(rng, rng.uniform(0.3, 0.5), rng.uniform(0.7, 1.2), **t)
    if kind == "torus":
        return textured_torus(rng, 1.0, rng.uniform(0.25, 0.45), **t)
    if kind == "capsule":
        return textured_capsule(rng, rng.uniform(0.3, 0.45), rng.uniform(0.5, 1.0), **t)
    if kind == "mug":
        return textured_mug(rng, rng.uniform(0.35, 0.45), 1.0, **t)
    raise ValueError(f"unknown demo shape {kind!r}; valid: {', '.join(KINDS)}")


# --------------------------------------------------------------------------------------------
# Scenes of several photo-textured objects (the 3D stage of pretraining)
# --------------------------------------------------------------------------------------------


def photo_texture(photos: Sequence[np.ndarray]) -> TextureSource:
    """A texture source that crops a random square of a random photo (area-resized).

    Args:
        photos: RGB uint8 images, each at least 64 px on its shorter side.
    """
    if not photos:
        raise ValueError("photo_texture needs at least one photo")

    def texture(rng: np.random.Generator, size: int) -> np.ndarray:
        img = photos[int(rng.integers(len(photos)))]
        h, w = img.shape[:2]
        side = max(16, int(min(h, w) * rng.uniform(0.3, 1.0)))
        y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        crop = img[y0 : y0 + side, x0 : x0 + side]
        interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
        return np.ascontiguousarray(cv2.resize(crop, (size, size), interpolation=interp))

    return texture


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return trimesh.transformations.quaternion_matrix(q)


def scene_mesh(
    rng: np.random.Generator, texture: TextureSource, n_objects: tuple[int, int] = (2, 4)
) -> trimesh.Trimesh:
    """Several procedural shapes, randomly posed and touching or overlapping, as one mesh.

    Each shape has its own texture (one ``texture`` draw); the atlases are tiled into one square
    texture (a 2 x 2 grid of tiles holds up to 4 objects) and the UVs moved into each tile, so
    the scene is one OBJ + MTL + PNG that the renderer and ``synth.meshes`` read like any scan.
    Shapes sit within about one unit of the centre, so views see them occlude each other.
    """
    k = int(rng.integers(n_objects[0], n_objects[1] + 1))
    grid = math.ceil(math.sqrt(k))
    parts, tiles = [], []
    for i in range(k):
        kind = KINDS[int(rng.integers(len(KINDS)))]
        part = demo_mesh(kind, rng, texture)
        scale = rng.uniform(0.5, 1.0)
        offset = rng.uniform(-0.8, 0.8, 3) if i else np.zeros(3)
        transform = _random_rotation(rng)
        transform[:3, :3] *= scale
        transform[:3, 3] = offset
        normals = part.vertex_normals @ transform[:3, :3].T
        part.apply_transform(transform)
        part.vertex_normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
        parts.append(part)
        tiles.append(np.asarray(part.visual.material.image.convert("RGB")))
    size = tiles[0].shape[0]
    atlas = np.zeros((grid * size, grid * size, 3), np.uint8)
    uvs, vertices, normals, faces, offset = [], [], [], [], 0
    for i, (part, tile) in enumerate(zip(parts, tiles)):
        row, col = divmod(i, grid)
        # OBJ UVs have v up: tile row 0 is the top of the image, i.e. the highest v.
        atlas[row * size : (row + 1) * size, col * size : (col + 1) * size] = tile
        uv = np.asarray(part.visual.uv, np.float64)
        uvs.append((uv + [col, grid - 1 - row]) / grid)
        vertices.append(part.vertices)
        normals.append(part.vertex_normals)
        faces.append(part.faces + offset)
        offset += len(part.vertices)
    material = trimesh.visual.material.SimpleMaterial(
        image=Image.fromarray(atlas), diffuse=[255, 255, 255, 255], name=_MTL_NAME
    )
    visual = trimesh.visual.TextureVisuals(uv=np.concatenate(uvs), material=material)
    mesh = trimesh.Trimesh(
        np.concatenate(vertices), np.concatenate(faces), visual=visual, process=False,
        validate=False,
    )  # fmt: skip
    mesh.vertex_normals = np.concatenate(normals)
    return mesh


def write_scene_meshes(
    out_dir: str | Path,
    photos: Sequence[np.ndarray],
    n: int,
    seed: int = 0,
    n_objects: tuple[int, int] = (2, 4),
) -> list[Path]:
    """Write ``n`` scenes of photo-textured shapes as ``out_dir/scene/scene_<i>/{model.obj,
    model.mtl, texture.png}`` (the "obj" layout; category ``scene``).

    Scene ``i`` is drawn from ``default_rng([seed, i])``: byte-identical for the same photos and
    seed, independent of ``n``; finished scenes are skipped (files are renamed into place).
    """
    out_dir = Path(out_dir)
    texture = photo_texture(photos)
    folders = []
    for i in range(n):
        folder = out_dir / "scene" / f"scene_{i:04d}"
        folders.append(folder)
        files = [folder / "texture.png", folder / "model.mtl", folder / "model.obj"]
        if all(f.is_file() for f in files):
            continue
        mesh = scene_mesh(np.random.default_rng([seed, i]), texture, n_objects)
        header = f"# omniglue-adapt procedural scene, seed {seed}, scene {i}\n"
        _write_object(files, mesh, header, f"scene_{i:04d}")
    return folders


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def write_demo_meshes(out_dir: str | Path, n: int = 6, seed: int = 0) -> list[Path]:
    """Write ``n`` procedural objects as ``out_dir/<kind>/<kind>_<i>/{model.obj, model.mtl,
    texture.png}`` (the "obj" layout of :func:`synth.meshes.scan_meshes`).

    Object ``i`` is ``KINDS[i % len(KINDS)]`` drawn from ``default_rng([seed, i])``, so files
    are byte-identical for the same seed and do not depend on ``n``. Objects whose three files
    exist already are skipped (idempotent; files are renamed into place, so an interrupted
    write is redone). Returns the ``n`` object folders.
    """
    out_dir = Path(out_dir)
    folders = []
    for i in range(n):
        kind = KINDS[i % len(KINDS)]
        folder = out_dir / kind / f"{kind}_{i:03d}"
        folders.append(folder)
        files = [folder / "texture.png", folder / "model.mtl", folder / "model.obj"]
        header = f"# omniglue-adapt procedural demo mesh: {kind}, seed {seed}, object {i}\n"
        if all(f.is_file() for f in files) and _written_with(files[2], header):
            continue
        for f in files[1:]:  # never replace a file that no demo-meshes run wrote
            if f.exists() and not _written_with(f, header):
                raise OutputPathError(
                    f"{f} exists and is not the demo mesh this command writes there (seed "
                    f"{seed}, object {i}); choose an empty --out for the demo meshes"
                )
        mesh = demo_mesh(kind, np.random.default_rng([seed, i]))
        _write_object(files, mesh, header, f"{kind}_{i:03d}")
    return folders


def _written_with(path: Path, header: str) -> bool:
    """Whether the text file ``path`` starts with ``header`` (a demo mesh of that seed)."""
    try:
        with open(path, "rb") as f:
            return f.read(len(header.encode())) == header.encode()
    except OSError:
        return False


def _write_object(files: list[Path], mesh: trimesh.Trimesh, header: str, name: str) -> None:
    """``files`` = [texture.png, model.mtl, model.obj] of one textured mesh, each renamed into
    place (an interrupted write leaves no partial file)."""
    files[0].parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(files[0], _png_bytes(mesh.visual.material.image))
    _write_atomic(files[1], _mtl_text(header).encode())
    _write_atomic(files[2], _obj_text(mesh, header, name).encode())


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _png_bytes(image: Image.Image) -> bytes:
    buf = BytesIO()
    image.save(buf, format="PNG", compress_level=1)  # noisy images: zlib effort buys little
    return buf.getvalue()


def _mtl_text(header: str) -> str:
    return (
        f"{header}newmtl {_MTL_NAME}\nKa 1.000000 1.000000 1.000000\n"
        "Kd 1.000000 1.000000 1.000000\nKs 0.000000 0.000000 0.000000\nd 1.000000\n"
        "illum 1\nmap_Kd texture.png\n"
    )


def _obj_text(mesh: trimesh.Trimesh, header: str, name: str) -> str:
    """OBJ text with one v/vt/vn per vertex (so indices coincide) and fixed 6-decimal floats."""
    out = StringIO()
    out.write(f"{header}mtllib model.mtl\no {name}\n")
    np.savetxt(out, mesh.vertices, fmt="v %.6f %.6f %.6f")
    np.savetxt(out, mesh.visual.uv, fmt="vt %.6f %.6f")
    np.savetxt(out, mesh.vertex_normals, fmt="vn %.6f %.6f %.6f")
    out.write(f"usemtl {_MTL_NAME}\n")
    f = mesh.faces + 1
    np.savetxt(out, np.repeat(f, 3, axis=1), fmt="f %d/%d/%d %d/%d/%d %d/%d/%d")
    return out.getvalue()
