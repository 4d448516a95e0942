"""Pictures of what the rays did: the patches, the rays, their inside spans, the result boxes.

A user checking why a volume is off wants to *see* the rays, where they enter and leave the
solid, and the patches they hit.  :func:`show` draws, in one pyvista scene:

* the model's surface, evaluated from the bicubic patches themselves (not from OCCT), on a
  grid per patch, with trimmed faces trimmed: every grid point's patch (s, t) goes through
  :meth:`Model.patch_uv` to face (u, v) and :meth:`Model.face_contains` decides whether it
  is on the face.  Patches that straddle a trim loop are evaluated on a finer grid carrying
  a signed distance to the loops (in mm, through the face's ``uv_scale``), and the
  triangles are clipped at distance zero, so holes come out round, not staircased.  The
  surface is translucent (the spans are inside it); patches some ray crosses are tinted;
* the rays as lines: faint where they are outside the solid, thick in the span colour
  over the inside spans of :func:`solidray.grouping.spans`;
* entry, exit and touch points of the crossings;
* rays that grouping reports *inconsistent* in a warning colour, along their whole length;
* optionally (``depth``) the result subpatches of :func:`solidray.allhits.all_hits` at
  that maximum subdivision level, each drawn as the bounding box of its control points,
  the subpatch computed from its (u0, u1, v0, v1) by blossoming (the paper's Fig. 10 at
  3 levels shows these boxes).  Results whose centre is trimmed away are drawn lighter.

The rays (:func:`choose_rays`) are parallel, in one fixed generic direction (along no
axis or axis plane), through the model's bounding box; their offsets form a golden-ratio
lattice across the box, so the lines are evenly spaced on the screen for the fixed camera
(which looks across the rays) and still sample the box in depth.

``solidray show FILE.step [--rays N] [--depth D] [--screenshot OUT.png]`` opens an
interactive window, or with ``--screenshot`` renders off-screen and writes a PNG; that
works without a display (VTK's EGL render window, Mesa's software driver).

This is the one module of solidray that imports pyvista, and it does so lazily, inside the
functions that draw: importing :mod:`solidray.viz` costs nothing.
"""
from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bezier import grid_derivatives, subpatch, unit_direction
from .bezier import subpatch as subpatch_control_points  # public name of the viewer's API

__all__ = ["COLORS", "DEFAULT_RAYS", "RAY_DIRECTION", "View", "VizError", "choose_rays",
           "subpatch_control_points", "subpatch_boxes", "surface_mesh", "show",
           "add_arguments", "run"]

#: Rays drawn by default.
DEFAULT_RAYS = 24
#: Most rays accepted (beyond this the picture is a blur and the spans take long).
MAX_RAYS = 5000
#: Window (and screenshot) size in pixels.
WINDOW_SIZE = (1280, 960)
#: The rays' direction: generic, along no axis or axis plane (unit vector).
RAY_DIRECTION = tuple(np.array([0.8017, 0.3301, -0.4983]) / np.linalg.norm([0.8017, 0.3301, -0.4983]))
#: Elevation (degrees) of the camera above the plane through the rays and the vertical.
CAMERA_ELEVATION = 28.0
#: The rays' ends and the model's box fill this fraction of the view (half-width in
#: normalized device coordinates).
CAMERA_FILL = 0.92
#: Surface grid: cells about 1/CELLS_PER_DIAGONAL of the model's diagonal, each patch
#: between MIN_CELLS and MAX_CELLS cells a side, coarser where the model would need more
#: than SURFACE_BUDGET grid vertices in all.
CELLS_PER_DIAGONAL = 80
SURFACE_BUDGET = 100_000
MIN_CELLS, MAX_CELLS = 2, 24
#: Patches that straddle a trim loop get FINE_CELLS_PER_LOOP cells across the face's
#: smallest loop, up to FINE_MAX_CELLS a side.
FINE_CELLS_PER_LOOP = 16
FINE_MAX_CELLS = 160

#: RGB in [0, 1] of everything drawn.  Hues are kept apart so that a picture can be read,
#: and tested, by colour: the surface is blue, spans red, the warning colour orange.
COLORS = {
    "background": (1.0, 1.0, 1.0),
    "surface": (0.45, 0.62, 0.90),
    "surface_hit": (0.25, 0.42, 0.85),
    "span": (0.95, 0.0, 0.0),
    "outside": (0.55, 0.55, 0.55),
    "entry": (0.0, 0.62, 0.0),
    "exit": (0.45, 0.0, 0.65),
    "touch": (0.15, 0.15, 0.15),
    "inconsistent": (1.0, 0.55, 0.0),
    "inconsistent_hit": (0.55, 0.22, 0.0),
    "box": (0.10, 0.10, 0.10),
    "box_trimmed": (0.65, 0.65, 0.65),
    "text": (0.0, 0.0, 0.0),
}
#: The surface is translucent: the spans are inside it.
OPACITY = {"surface": 0.3, "surface_hit": 0.3}


class VizError(ValueError):
    """Bad input to the viewer (one-line message; the CLI exits with status 2)."""


# ---------------------------------------------------------------------------------------
# Geometry (numpy only)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def subpatch_boxes(control_points, u0, u1, v0, v1):
    """Bounding boxes of the subpatches' control points: ((n, 3) lo, (n, 3) hi).

    ``u0, u1, v0, v1`` ((n,) float, one per patch of ``control_points``) must be finite
    with ``u0 <= u1``, ``v0 <= v1``; else a :class:`VizError`."""
    cp = np.asarray(control_points, dtype=np.float64)
    n = 1 if cp.ndim == 3 else cp.shape[0]
    uv = [np.asarray(x, dtype=np.float64).reshape(-1) for x in (u0, u1, v0, v1)]
    if any(x.shape != (n,) for x in uv):
        raise VizError(f"u0, u1, v0, v1 must hold one value per patch ({n}), got "
                       f"{[x.shape[0] for x in uv]}")
    if not all(np.isfinite(x).all() for x in uv) or not np.isfinite(cp).all():
        raise VizError("subpatch bounds and control points must be finite")
    if np.any(uv[0] > uv[1]) or np.any(uv[2] > uv[3]):
        raise VizError("subpatch bounds must have u0 <= u1 and v0 <= v1")
    sub = subpatch(cp, *uv)
    return sub.min(axis=(1, 2)), sub.max(axis=(1, 2))


def _patch_grid(cp, cells):
    """Samples of patches on a uniform (cs+1) x (ct+1) grid of (s, t).

    Returns s (cs+1,), t (ct+1,), points (P, cs+1, ct+1, 3) and the unnormalized normals
    dS/ds x dS/dt there.
    """
    s = np.linspace(0.0, 1.0, cells[0] + 1)
    t = np.linspace(0.0, 1.0, cells[1] + 1)
    pts, ds, dt = grid_derivatives(cp, s, t)
    return s, t, pts, np.cross(ds, dt)


def _grid_triangles(n_patches, cells):
    """(P * 2 cs ct, 3) vertex indices of the triangles of P uniform grids."""
    cs, ct = cells
    k = ct + 1
    i, j = np.meshgrid(np.arange(cs), np.arange(ct), indexing="ij")
    a = (i * k + j).reshape(-1)
    tri = np.concatenate([np.stack([a, a + k, a + k + 1], axis=1),
                          np.stack([a, a + k + 1, a + 1], axis=1)])
    off = (np.arange(n_patches) * (cs + 1) * k)[:, None, None]
    return (tri[None] + off).reshape(-1, 3)


def _uv_scale(face):
    scale = np.asarray(face.uv_scale, dtype=np.float64)
    return np.where(scale > 0.0, scale, 1.0)


def _loop_points(face, spacing):
    """Points along a face's trim loops in scaled (u, v) (mm), no two further than spacing."""
    scale = _uv_scale(face)
    out = []
    for lp in face.loops:
        p = np.asarray(lp, dtype=np.float64) * scale
        if len(p) < 2:
            out.append(p)
            continue
        seg = np.diff(p, axis=0)
        n = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / spacing)).astype(np.int64)
        f = np.concatenate([np.arange(m) / m for m in n])
        start = np.repeat(p[:-1], n, axis=0)
        out.append(start + np.repeat(seg, n, axis=0) * f[:, None])
    out.append(np.zeros((0, 2)))
    return np.concatenate(out)


def _trim_field(model, patch_ids, s, t, need_distance):
    """On a patch grid: inside mask (P, a, b) and, if asked, the signed distance (mm, in
    face (u, v) through ``uv_scale``) to the face's trim loops, positive on the face."""
    n_p = len(patch_ids)
    shape = (n_p, len(s), len(t))
    ss = np.broadcast_to(s[None, :, None], shape).reshape(-1)
    tt = np.broadcast_to(t[None, None, :], shape).reshape(-1)
    pid = np.repeat(patch_ids, len(s) * len(t))
    face = model.patches.face[pid]
    u, v = model.patch_uv(pid, ss, tt)
    inside = model.face_contains(face, u, v)
    if not need_distance:
        return inside.reshape(shape), None
    from scipy.spatial import cKDTree
    field_ = np.where(inside, 1.0, -1.0)
    pm = model.patches.param_map[patch_ids]
    for f in np.unique(face[face >= 0]):
        sel = face == f
        fc = model.faces[int(f)]
        scale = _uv_scale(fc)
        q = np.stack([u[sel], v[sel]], axis=1) * scale
        # loop points a tenth of a grid cell apart
        on_f = model.patches.face[patch_ids] == f
        cell = min((np.abs(pm[on_f, 1] - pm[on_f, 0]).max() * scale[0]) / (len(s) - 1),
                   (np.abs(pm[on_f, 3] - pm[on_f, 2]).max() * scale[1]) / (len(t) - 1))
        lp = _loop_points(fc, max(cell, 1e-12) / 10.0)
        if lp.shape[0] == 0:
            continue
        dist, _ = cKDTree(lp).query(q)
        field_[sel] = np.where(inside[sel], dist, -dist)
    return inside.reshape(shape), field_.reshape(shape)


def _cells_per_patch(cp):
    """(P, 2) int: grid cells in s and in t per patch, from the control net's size."""
    len_s = np.linalg.norm(np.diff(cp, axis=1), axis=-1).sum(axis=1).max(axis=1)
    len_t = np.linalg.norm(np.diff(cp, axis=2), axis=-1).sum(axis=2).max(axis=1)
    extent = np.stack([len_s, len_t], axis=1)
    diag = float(np.linalg.norm(cp.max(axis=(0, 1, 2)) - cp.min(axis=(0, 1, 2))))
    cell = max(diag, 1e-300) / CELLS_PER_DIAGONAL
    while True:
        cells = np.clip(np.ceil(extent / cell), MIN_CELLS, MAX_CELLS).astype(np.int64)
        if (cells + 1).prod(axis=1).sum() <= SURFACE_BUDGET or cells.max() == MIN_CELLS:
            return cells
        cell *= 1.25


def _by_cells(ids, cells):
    """Split patch ids into groups of equal (cs, ct)."""
    if len(ids) == 0:
        return []
    key, inv = np.unique(cells[ids], axis=0, return_inverse=True)
    return [(ids[inv.reshape(-1) == k], (int(key[k, 0]), int(key[k, 1])))
            for k in range(key.shape[0])]


def surface_mesh(source, cells=None):
    """The model's surface as a triangle mesh (pyvista PolyData), trimmed faces trimmed.

    Each patch is evaluated on a uniform grid of its (s, t), about
    1/:data:`CELLS_PER_DIAGONAL` of the model's size a cell.  With a model, every grid
    point goes to face (u, v) through ``patch_uv`` and ``face_contains`` says whether it
    is on the face: patches wholly off their face are dropped, wholly on it are kept, and
    those cut by a trim loop are evaluated again more finely (:data:`FINE_CELLS_PER_LOOP`
    cells across the face's smallest loop) with the signed distance to the loops, and
    their triangles are clipped where that distance is zero.

    Parameters
    ----------
    source : Model, PatchSet or (P, 4, 4, 3) float
        A :class:`~solidray.cad_import.Model` (anything with ``face_contains`` and
        ``patch_uv``) is trimmed; bare patches are drawn whole.
    cells : int, optional
        Grid cells a side for every patch (default: by patch size, as above).

    Returns
    -------
    pyvista.PolyData
        Triangles; point data ``Normals``: the patches' outward unit normals; cell data
        ``patch``: the patch index of each triangle.
    """
    pv = _pyvista()
    model = source if hasattr(source, "face_contains") else None
    cp = _control_points(source)
    ps = source.patches if model is not None else None
    sign = ps.sign.astype(np.float64) if ps is not None \
        else np.asarray(getattr(source, "sign", np.ones(cp.shape[0])), dtype=np.float64)
    n_p = cp.shape[0]
    if n_p == 0:
        return pv.PolyData()
    if cells is None:
        cells = _cells_per_patch(cp)
    else:
        cells = np.full((n_p, 2), _check_int("cells", cells, 1, FINE_MAX_CELLS))
    groups = [(ids, c, False) for ids, c in _by_cells(np.arange(n_p), cells)]
    if model is not None:
        groups = []
        mixed = np.zeros(n_p, bool)
        for ids, c in _by_cells(np.arange(n_p), cells):
            s, t, _, _ = _patch_grid(cp[ids[:1]], c)
            inside, _ = _trim_field(model, ids, s, t, False)
            n_in = inside.reshape(len(ids), -1).sum(axis=1)
            whole = n_in == inside[0].size
            mixed[ids[~whole & (n_in > 0)]] = True
            groups.append((ids[whole], c, False))
        # Patches cut by a trim loop: finer cells, by the face's smallest loop
        for f in np.unique(ps.face[mixed]):
            ids = np.nonzero(mixed & (ps.face == f))[0]
            fine = cells[ids].max(axis=0)
            if f >= 0:
                fc = model.faces[int(f)]
                scale = _uv_scale(fc)
                loop = min((np.ptp(np.asarray(lp) * scale, axis=0).max() for lp in fc.loops
                            if len(lp) > 1), default=0.0)
                pm = ps.param_map[ids]
                extent = (np.abs(pm[:, [1, 3]] - pm[:, [0, 2]]) * scale).max(axis=0)
                if loop > 0.0:
                    fine = np.clip(np.ceil(FINE_CELLS_PER_LOOP * extent / loop), fine,
                                   FINE_MAX_CELLS).astype(np.int64)
            groups.append((ids, (int(fine[0]), int(fine[1])), True))
    pieces = []
    for ids, c, trimmed in groups:
        if len(ids) == 0:
            continue
        s, t, pts, nrm = _patch_grid(cp[ids], c)
        nrm = nrm * sign[ids][:, None, None, None]
        length = np.linalg.norm(nrm, axis=-1, keepdims=True)
        nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
        mesh = pv.PolyData.from_regular_faces(pts.reshape(-1, 3), _grid_triangles(len(ids), c))
        mesh.point_data["Normals"] = nrm.reshape(-1, 3)
        mesh.point_data.active_normals_name = "Normals"
        mesh.cell_data["patch"] = np.repeat(ids, 2 * c[0] * c[1])
        if trimmed:
            _, fld = _trim_field(model, ids, s, t, True)
            mesh.point_data["trim"] = fld.reshape(-1)
            mesh = mesh.clip_scalar(scalars="trim", value=0.0, invert=False)
            if mesh.n_cells == 0:
                continue
            if not isinstance(mesh, pv.PolyData):
                mesh = mesh.extract_surface(algorithm=None)
            mesh.point_data.remove("trim")
        pieces.append(mesh)
    if not pieces:
        return pv.PolyData()
    out = pieces[0].merge(pieces[1:], merge_points=False) if len(pieces) > 1 else pieces[0]
    if not isinstance(out, pv.PolyData):
        out = out.extract_surface(algorithm=None)
    return out


# ---------------------------------------------------------------------------------------
# Rays


def _control_points(source) -> np.ndarray:
    from .allhits import check_patches
    ps = getattr(source, "patches", source)
    return check_patches(ps)


def _bounds(cp):
    if cp.shape[0] == 0:
        raise VizError("the model has no patches to draw")
    return cp.min(axis=(0, 1, 2)), cp.max(axis=(0, 1, 2))


def _frame(direction):
    """Ray direction d, camera direction c (towards the viewer), and the ray offsets'
    axes: w across the rays on the screen, n towards the viewer (both perpendicular to d)."""
    # (scaled first: a (1e308, 1e308, 1e308) direction overflowed its norm into NaN rays)
    d = unit_direction(direction, VizError)
    up = np.array([0.0, 0.0, 1.0])
    side = np.cross(d, up)
    if np.linalg.norm(side) < 1e-6:
        side = np.cross(d, np.array([0.0, 1.0, 0.0]))
    side = _unit(side)
    el = math.radians(CAMERA_ELEVATION)
    # perpendicular to the rays, tilted up out of the horizontal by the elevation
    vert = _unit(np.cross(side, d))
    if vert[2] < 0:
        vert = -vert
    cam = _unit(math.cos(el) * side + math.sin(el) * vert)
    w = _unit(np.cross(d, cam))
    n = np.cross(w, d)
    return d, cam, w, n


def _shadow_interval(x, y, a):
    """For each a, the y-interval of the convex hull of points (x, y) at x = a.

    Falls back to the points' whole y-range where the hull is degenerate."""
    lo = np.full(a.shape, y.min())
    hi = np.full(a.shape, y.max())
    try:
        from scipy.spatial import ConvexHull
        hull = ConvexHull(np.column_stack([x, y]))
        v = hull.points[hull.vertices]
    except Exception:  # flat or degenerate shadow: qhull refuses it
        return lo, hi
    p, q = v, np.roll(v, -1, axis=0)
    x0, x1 = np.minimum(p[:, 0], q[:, 0]), np.maximum(p[:, 0], q[:, 0])
    for k, ak in enumerate(a):
        e = (x0 <= ak) & (ak <= x1) & (x1 > x0)
        if not e.any():
            continue
        f = (ak - p[e, 0]) / (q[e, 0] - p[e, 0])
        yy = p[e, 1] + f * (q[e, 1] - p[e, 1])
        lo[k], hi[k] = yy.min(), yy.max()
    return lo, hi


def choose_rays(source, n=DEFAULT_RAYS, direction=None):
    """Parallel rays through the model's bounding box in a generic direction.

    Parameters
    ----------
    source : Model, PatchSet or (P, 4, 4, 3) float
    n : int
        Number of rays.
    direction : (3,) float, optional
        Default :data:`RAY_DIRECTION`.

    Returns
    -------
    origins : (n, 3) float
        A little before each ray enters the model's bounding box, so outside every solid.
    directions : (n, 3) float
        Unit, all equal.
    lengths : (n,) float
        Ray j is drawn from its origin to ``origins[j] + lengths[j] * direction``, a little
        past where it leaves the box.

    The offsets of ray j in the plane perpendicular to the rays go by the fractions
    ``((j + 1/2) / n, frac(1/2 + j phi))`` (phi the golden ratio): the first along ``w``
    (across the rays on the screen) over the control points' extent, the second along
    ``n`` (towards the viewer) over the control points' convex hull at that ``w``.  The
    rays' lines are evenly spaced on the screen, spread in depth, and every ray goes
    through the hull of the control points (which holds the model).
    """
    n = _check_int("rays", n, 1, MAX_RAYS)
    cp = _control_points(source)
    lo, hi = _bounds(cp)
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-300)
    d, _, w, nv = _frame(RAY_DIRECTION if direction is None else direction)
    # The offsets cover the model's shadow on the plane across the rays (its control
    # points' extent there, which hugs curved parts better than the box's corners)
    pts = cp.reshape(-1, 3) - centre
    pw, pn = pts @ w, pts @ nv
    j = np.arange(n)
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    fa = (j + 0.5) / n
    fb = np.mod(0.5 + j * golden, 1.0)
    a = pw.min() + (pw.max() - pw.min()) * (0.02 + 0.96 * fa)
    b_lo, b_hi = _shadow_interval(pw, pn, a)
    b = b_lo + (b_hi - b_lo) * (0.05 + 0.9 * fb)
    base = centre + a[:, None] * w + b[:, None] * nv - 1.2 * radius * d
    # Where each ray is inside the box (slabs; zero direction components are fine)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - base) / d
        t2 = (hi - base) / d
    flat = d == 0.0
    inside_flat = (base >= lo) & (base <= hi)
    t1 = np.where(flat, np.where(inside_flat, -np.inf, np.inf), t1)
    t2 = np.where(flat, np.where(inside_flat, np.inf, -np.inf), t2)
    t_in = np.minimum(t1, t2).max(axis=1)
    t_out = np.maximum(t1, t2).min(axis=1)
    miss = ~(t_in <= t_out)
    t_in = np.where(miss, 1.2 * radius, t_in)
    t_out = np.where(miss, 1.2 * radius, t_out)
    margin = 0.15 * radius
    origins = base + (t_in - margin)[:, None] * d
    return origins, np.tile(d, (n, 1)), (t_out - t_in) + 2.0 * margin


def _outside_parts(n_rays, lengths, ray, t0, t1):
    """Complement of the spans in [0, lengths[r]] per ray r: (ray, start, end) arrays."""
    out_r, out_a, out_b = [], [], []
    order = np.lexsort((t0, ray))
    ray, t0, t1 = ray[order], t0[order], t1[order]
    k = 0
    for r in range(n_rays):
        cur = 0.0
        while k < len(ray) and ray[k] == r:
            if t0[k] > cur:
                out_r.append(r), out_a.append(cur), out_b.append(min(t0[k], lengths[r]))
            cur = max(cur, t1[k])
            k += 1
        if cur < lengths[r]:
            out_r.append(r), out_a.append(cur), out_b.append(lengths[r])
    return np.array(out_r, np.int64), np.array(out_a), np.array(out_b)


def _segments(pv, a, b):
    """PolyData of line segments a[i] -> b[i]."""
    n = a.shape[0]
    pts = np.empty((2 * n, 3))
    pts[0::2] = a
    pts[1::2] = b
    lines = np.empty((n, 3), np.int64)
    lines[:, 0] = 2
    lines[:, 1] = 2 * np.arange(n)
    lines[:, 2] = 2 * np.arange(n) + 1
    return pv.PolyData(pts, lines=lines.reshape(-1))


def _box_lines(pv, lo, hi):
    """PolyData of the 12 edges of each box."""
    n = lo.shape[0]
    c = np.empty((n, 8, 3))
    for k in range(8):
        c[:, k, 0] = np.where(k & 1, hi[:, 0], lo[:, 0])
        c[:, k, 1] = np.where(k & 2, hi[:, 1], lo[:, 1])
        c[:, k, 2] = np.where(k & 4, hi[:, 2], lo[:, 2])
    edges = np.array([(a, b) for a in range(8) for b in range(8)
                      if a < b and bin(a ^ b).count("1") == 1])
    off = (8 * np.arange(n))[:, None, None]
    e = (edges[None] + off).reshape(-1, 2)
    lines = np.hstack([np.full((e.shape[0], 1), 2), e]).astype(np.int64)
    return pv.PolyData(c.reshape(-1, 3), lines=lines.reshape(-1))


# ---------------------------------------------------------------------------------------
# The scene


@dataclass
class View:
    """What :func:`show` drew, and how to find it in the picture.

    Attributes
    ----------
    origins, directions : (R, 3) float
        The rays as drawn (unit directions): :func:`choose_rays`' origins plus the
        ``nudge`` that grouping's repair gave a ray, so that spans' and crossings' t are
        measured from them.  Ray r is drawn over t in [0, lengths[r]].
    lengths : (R,) float
    spans : object
        :func:`solidray.grouping.spans` of the rays (``ray``, ``t_enter``, ``t_exit``,
        ``inconsistent``, ``crossings`` ...).
    hits : Hits or None
        The results at ``depth`` whose boxes are drawn.
    box_lo, box_hi : (n, 3) float
        Those boxes; ``box_on_face`` (n,) bool: the result's centre is on its trimmed face.
    depth : int or None
    world_to_ndc : (4, 4) float
        The camera's composite projection matrix (homogeneous world point to normalized
        device coordinates in [-1, 1]^2) after the render.
    window_size : (int, int)
        (width, height) in pixels.
    screenshot : Path or None
    counts : dict
        Rays, spans, crossings, inconsistent rays, boxes, patches drawn.
    """

    origins: np.ndarray
    directions: np.ndarray
    lengths: np.ndarray
    spans: object
    hits: object
    box_lo: np.ndarray
    box_hi: np.ndarray
    box_on_face: np.ndarray
    depth: int | None
    world_to_ndc: np.ndarray
    window_size: tuple
    screenshot: Path | None
    counts: dict = field(default_factory=dict)

    def to_pixels(self, points):
        """Pixel (column, row) of world points, row 0 at the top of the image: (n, 2) float."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        h = np.hstack([p, np.ones((p.shape[0], 1))]) @ self.world_to_ndc.T
        ndc = h[:, :2] / h[:, 3:4]
        w, ht = self.window_size
        return np.stack([(ndc[:, 0] + 1.0) * 0.5 * w, (1.0 - ndc[:, 1]) * 0.5 * ht], axis=1)

    def span_points(self, f=0.5):
        """World points a fraction f along each span: (n_spans, 3)."""
        s = self.spans
        t = s.t_enter + f * (s.t_exit - s.t_enter)
        return self.origins[s.ray] + t[:, None] * self.directions[s.ray]


def _pyvista():
    """Import pyvista: the only place solidray does."""
    import pyvista
    return pyvista


def _plotter(pv, interactive, size):
    """A plotter; off-screen without a display goes straight to VTK's EGL window.

    Without it VTK tries X first, prints "bad X server connection" and then falls back to
    EGL anyway.  VTK reads ``VTK_DEFAULT_OPENGL_WINDOW`` when it creates the window; the
    variable is restored afterwards (a user's own setting is left alone).
    """
    key = "VTK_DEFAULT_OPENGL_WINDOW"
    set_here = not interactive and not _has_display() and key not in os.environ
    if set_here:
        os.environ[key] = "vtkEGLRenderWindow"
    try:
        return pv.Plotter(off_screen=not interactive, window_size=list(size))
    finally:
        if set_here:
            os.environ.pop(key, None)


def _has_display() -> bool:
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _check_int(name, value, lo, hi):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise VizError(f"{name} must be an integer from {lo} to {hi}, got {value!r}")
    return int(value)


def _check_screenshot(path):
    p = Path(path)
    if p.suffix.lower() != ".png":
        raise VizError(f"{p}: the screenshot must be a .png file")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise VizError(f"{p}: {parent} {what}")
    if p.is_dir():
        raise VizError(f"{p}: is a directory")
    return p


def show(source, rays=DEFAULT_RAYS, depth=None, screenshot=None, *, window_size=None,
         direction=None, config=None, legend=True, interactive=None) -> View:
    """Draw the model, rays, spans, crossings and (optionally) result boxes.

    Parameters
    ----------
    source : str, os.PathLike, Model, PatchSet or (P, 4, 4, 3) float
        A STEP file is read with :func:`solidray.cad_import.load_step`.
    rays : int
        Number of rays (:func:`choose_rays`).
    depth : int, optional
        Draw the result boxes of ``all_hits`` with ``KernelConfig(max_depth=depth)`` (and
        the bits of ``config``).
    screenshot : str or os.PathLike, optional
        Render off-screen and write this PNG instead of opening a window.
    window_size : (int, int), optional
        Default :data:`WINDOW_SIZE`.
    direction : (3,) float, optional
        Ray direction (default :data:`RAY_DIRECTION`).
    config : KernelConfig, optional
        Kernel parameters for the spans (default: grouping's default).
    legend : bool
        Draw the legend and the title line.
    interactive : bool, optional
        Open a window (default: when there is no screenshot).

    Returns
    -------
    View

    Raises
    ------
    ValueError
        A missing or bad STEP file (:class:`~solidray.cad_import.CadImportError`), bad
        arguments, or an interactive window asked for without a display (:class:`VizError`).
    """
    from .kernel import KernelConfig

    out = None if screenshot is None else _check_screenshot(screenshot)
    if interactive is None:
        interactive = out is None
    if interactive and not _has_display():
        raise VizError("no display for an interactive window (DISPLAY is not set); "
                       "give --screenshot OUT.png to render off-screen")
    n_rays = _check_int("rays", rays, 1, MAX_RAYS)
    if depth is not None:
        depth = _check_int("depth", depth, 1,
                           2 * (KernelConfig() if config is None else config).bits)
    size = tuple(WINDOW_SIZE if window_size is None else window_size)
    if len(size) != 2 or not all(isinstance(x, (int, np.integer)) and 16 <= x <= 8192 for x in size):
        raise VizError(f"window_size must be two integers from 16 to 8192, got {window_size!r}")

    if isinstance(source, (str, os.PathLike)):
        from .cad_import import load_step
        source = load_step(source)
    title = os.path.basename(getattr(source, "path", "") or "patches")

    from .grouping import spans as group_spans
    origins, dirs, lengths = choose_rays(source, n_rays, direction)
    sp = group_spans(source, origins, dirs, config, origins_outside=True)
    cr = sp.crossings
    nudge = getattr(sp, "nudge", None)
    if nudge is not None:
        origins = origins + np.asarray(nudge, dtype=np.float64)
    bad = np.zeros(n_rays, bool)
    bad[np.asarray(sp.inconsistent, np.int64)] = True

    hits, box_lo, box_hi, on_face = None, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, bool)
    cp = _control_points(source)
    if depth is not None:
        from .allhits import all_hits
        bits = KernelConfig().bits if config is None else config.bits
        hits = all_hits(cp, origins, dirs, KernelConfig(bits=bits, max_depth=depth))
        box_lo, box_hi = subpatch_boxes(cp[hits.patch], hits.u0, hits.u1, hits.v0, hits.v1)
        on_face = np.ones(len(hits), bool)
        if hasattr(source, "face_contains") and len(hits):
            u, v = source.patch_uv(hits.patch, hits.u, hits.v)
            on_face = source.face_contains(source.patches.face[hits.patch], u, v)

    # On inconsistent rays grouping gives no crossings: show the chip's results there
    # (those on their trimmed faces), so that one can see what confused it
    bad_pts = np.zeros((0, 3))
    if bad.any():
        from .allhits import all_hits
        idx = np.nonzero(bad)[0]
        h = all_hits(cp, origins[idx], dirs[idx], config)
        keep = np.ones(len(h), bool)
        if hasattr(source, "face_contains") and len(h):
            u, v = source.patch_uv(h.patch, h.u, h.v)
            keep = source.face_contains(source.patches.face[h.patch], u, v)
        r = idx[h.ray[keep]]
        bad_pts = origins[r] + h.t[keep][:, None] * dirs[r]

    pv = _pyvista()
    pl = _plotter(pv, interactive, size)
    try:
        pl.set_background(COLORS["background"])
        # Surface: patches some ray crosses are tinted
        surf = surface_mesh(source)
        hit_patches = np.zeros(cp.shape[0], bool)
        if len(cr.patch):
            hit_patches[np.asarray(cr.patch, np.int64)] = True
        if surf.n_cells:
            is_hit = hit_patches[surf.cell_data["patch"]]
            for mask, key, label in ((~is_hit, "surface", "surface (patches)"),
                                     (is_hit, "surface_hit", "patches crossed")):
                if mask.any():
                    part = surf.extract_cells(np.nonzero(mask)[0]).extract_surface(algorithm=None)
                    pl.add_mesh(part, color=COLORS[key], opacity=OPACITY[key],
                                smooth_shading=False, specular=0.2, label=label)
        # Rays: faint outside, thick inside
        ray_idx, a, b = _outside_parts(n_rays, lengths, np.asarray(sp.ray, np.int64),
                                       np.asarray(sp.t_enter, float), np.asarray(sp.t_exit, float))
        for mask, key, width, label in ((~bad[ray_idx], "outside", 1.5, "ray outside"),
                                        (bad[ray_idx], "inconsistent", 4.0, "inconsistent ray")):
            if mask.any():
                r = ray_idx[mask]
                seg = _segments(pv, origins[r] + a[mask, None] * dirs[r],
                                origins[r] + b[mask, None] * dirs[r])
                actor = pl.add_mesh(seg, color=COLORS[key], line_width=width, label=label,
                                    lighting=False)
                if key == "inconsistent":
                    _on_top(pl, actor)
        if len(sp.ray):
            r = np.asarray(sp.ray, np.int64)
            seg = _segments(pv, origins[r] + np.asarray(sp.t_enter)[:, None] * dirs[r],
                            origins[r] + np.asarray(sp.t_exit)[:, None] * dirs[r])
            pl.add_mesh(seg, color=COLORS["span"], line_width=5.0, lighting=False,
                        label="inside span")
        # Crossings
        kinds = np.asarray(cr.kind)
        radius = 0.5 * float(np.linalg.norm(cp.max(axis=(0, 1, 2)) - cp.min(axis=(0, 1, 2))))
        for k, key, label in ((1, "entry", "entry"), (-1, "exit", "exit"), (0, "touch", "touch")):
            m = kinds == k
            if m.any():
                r = np.asarray(cr.ray, np.int64)[m]
                p = origins[r] + np.asarray(cr.t)[m, None] * dirs[r]
                pl.add_mesh(pv.PolyData(p), color=COLORS[key], point_size=11.0,
                            render_points_as_spheres=True, label=label, lighting=False)
        if len(bad_pts):
            _on_top(pl, pl.add_mesh(pv.PolyData(bad_pts), color=COLORS["inconsistent_hit"],
                                    point_size=9.0, render_points_as_spheres=True,
                                    lighting=False, label="chip results, inconsistent rays"))
        # Result boxes
        for mask, key, label in ((on_face, "box", f"result boxes, depth {depth}"),
                                 (~on_face, "box_trimmed", "boxes trimmed away")):
            if depth is not None and mask.any():
                pl.add_mesh(_box_lines(pv, box_lo[mask], box_hi[mask]), color=COLORS[key],
                            line_width=1.0, lighting=False, label=label)
        if legend:
            text = (f"{title}: {n_rays} rays, {len(sp.ray)} inside spans, "
                    f"{len(sp.inconsistent)} inconsistent")
            if depth is not None:
                text += f"; {len(box_lo)} result boxes at depth {depth}"
            pl.add_text(text, position="upper_left", font_size=10, color=COLORS["text"])
            pl.add_legend(bcolor=(1.0, 1.0, 1.0), border=True, size=(0.17, 0.2),
                          loc="lower left", face="-")
        # Camera: from the side of the rays, a little above them
        d, cam, _, _ = _frame(RAY_DIRECTION if direction is None else direction)
        lo, hi = _bounds(cp)
        centre = 0.5 * (lo + hi)
        pl.camera_position = [tuple(centre + 4.0 * radius * cam), tuple(centre), (0.0, 0.0, 1.0)]
        _fit_camera(pl, np.vstack([origins, origins + lengths[:, None] * dirs,
                                   _corners(lo, hi)]), size)
        view = View(origins, dirs, lengths, sp, hits, box_lo, box_hi, on_face, depth,
                    _world_to_ndc(pl, size), size, out,
                    counts=dict(rays=n_rays, spans=len(sp.ray), crossings=len(cr.t),
                                inconsistent=len(sp.inconsistent), boxes=len(box_lo),
                                triangles=surf.n_cells))
        if out is not None:
            pl.screenshot(str(out))
        if interactive:
            pl.show()
        return view
    finally:
        pl.close()


def _on_top(pl, actor):
    """Move an actor to an overlay layer (same camera) drawn over everything else: a
    warning must not be dimmed by the translucent surface in front of it."""
    from vtkmodules.vtkRenderingCore import vtkRenderer
    over = getattr(pl, "_solidray_overlay", None)
    if over is None:
        over = vtkRenderer()
        over.SetLayer(1)
        over.InteractiveOff()
        over.SetActiveCamera(pl.renderer.GetActiveCamera())
        pl.ren_win.SetNumberOfLayers(2)
        pl.ren_win.AddRenderer(over)
        pl._solidray_overlay = over
    pl.renderer.RemoveActor(actor)
    over.AddActor(actor)


def _corners(lo, hi):
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])])


def _fit_camera(pl, points, size):
    """Fit points into the view: VTK's reset fits their bounding sphere (wide margins), so
    zoom until the farthest one is at CAMERA_FILL of the half-width in device coordinates."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    pl.reset_camera(bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]))
    h = np.hstack([points, np.ones((points.shape[0], 1))])
    for _ in range(3):  # zoom scales the view angle, not quite linear in NDC: iterate
        q = h @ _world_to_ndc(pl, size).T
        reach = np.abs(q[:, :2] / q[:, 3:4]).max()
        if not np.isfinite(reach) or reach <= 0:
            return
        pl.camera.zoom(CAMERA_FILL / reach)


def _world_to_ndc(pl, size):
    cam = pl.renderer.GetActiveCamera()
    m = cam.GetCompositeProjectionTransformMatrix(size[0] / size[1], -1.0, 1.0)
    return np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])


# ---------------------------------------------------------------------------------------
# Command line


def add_arguments(parser) -> None:
    parser.add_argument("file", metavar="FILE.step", help="STEP file to show")
    parser.add_argument("--rays", type=int, default=DEFAULT_RAYS,
                        help=f"number of rays (default {DEFAULT_RAYS})")
    parser.add_argument("--depth", type=int, default=None, metavar="D",
                        help="also draw the result boxes of the chip at maximum subdivision "
                             "level D (the paper's Fig. 10 uses 3)")
    parser.add_argument("--screenshot", metavar="OUT.png", default=None,
                        help="render off-screen (no display needed) and write this PNG "
                             "instead of opening a window")
    parser.add_argument("--size", type=int, nargs=2, default=list(WINDOW_SIZE),
                        metavar=("W", "H"), help="window size in pixels (default %(default)s)")


def run(args) -> int:
    view = show(args.file, rays=args.rays, depth=args.depth, screenshot=args.screenshot,
                window_size=tuple(args.size))
    c = view.counts
    line = (f"{c['rays']} rays, {c['spans']} inside spans, {c['crossings']} crossings, "
            f"{c['inconsistent']} inconsistent")
    if view.depth is not None:
        line += f", {c['boxes']} result boxes at depth {view.depth}"
    if view.screenshot is not None:
        line += f"; wrote {view.screenshot}"
    print(line)
    return 0
