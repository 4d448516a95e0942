"""Casting many rays against many patches through the chip.

:func:`all_hits` is the host of the chip: it culls patches per ray with a bounding volume
hierarchy of the patches' control-point boxes (and, for rays along the direction the
hierarchy was built for, :func:`build_bvh`'s ``direction``, with the patches' control-point
hulls projected along it, found through a grid of bins), prescales each surviving ray/patch pair
into the chip's frame, runs the chip's search (eight pairs side by side in all mode,
:mod:`solidray.kernel._lanes`; one at a time in nearest mode, :mod:`solidray.kernel._chip`),
and returns every result subpatch as flat parallel arrays sorted by (ray, t_in).

The work is split into chunks of rays; each chunk is one compiled, GIL-free call, and the
chunks run on a thread pool.  Each chunk's rows are copied to its offset in the output,
in ray order, so the output is the same bits whatever the number of threads.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numba import njit

from .kernel import KernelConfig
from .kernel._chip import (CALL, INLINE, JIT, grown, intersect_pair, slab_scalars, slab_widen,
                           workspace)
from .kernel._lanes import lane_workspace, search_pairs
from .patchset import PatchSet, coordinate_extremes
from . import tolerances
from .tolerances import UNIT_ROUNDOFF

__all__ = ["Hits", "PatchSet", "Bvh", "build_bvh", "all_hits", "check_rays", "check_patches",
           "check_range"]

# BVH leaves hold at most this many patches: a leaf test is one slab test per patch.
_LEAF_SIZE = 4

# Bins of the projected-hull grid per patch (a work setting, not a tolerance: it only
# decides how many candidates a ray's bin lists, never which pairs pass).
_BINS_PER_PATCH = 4

# The hull rectangles' padding (_projected_hulls), in units of u times the vertices'
# largest |a| + |b|: the hull test (_in_hull) lets a point through up to
# 16 u (|a| + |b|) (|e_a| + |e_b|) / |e|, at most 16 sqrt(2) = 22.6 u (|a| + |b|) outside
# an edge; 64 covers that with room for the point's own |a| + |b| and the rectangle's
# two roundings.
_RECT_PAD = 64.0


@dataclass(frozen=True)
class Hits:
    """Every result subpatch of a set of rays against a set of patches.

    Attributes
    ----------
    ray, patch : (n,) int
        Ray and patch index of each result.
    u0, u1, v0, v1 : (n,) float
        The result's parameter box on its original patch.
    t_in, t_out : (n,) float
        Where the ray is inside the result's padded box, in world distance along the unit
        direction from the ray's origin.
    depth : (n,) int
        Subdivision level of the result.
    normal : (n, 3) float
        Unit normal from the result's corner control points (dS/du x dS/dv orientation);
        zero for a subpatch collapsed to a point.
    nodes, subdivisions, results : (R,) int
        Per-ray counters: boxes tested by the chip (roots included), quadrant splits, and
        result subpatches.
    reduced : (R,) int
        Per ray, how many times a pair's results overflowed ``KernelConfig.max_results``
        (or its boxes ``KernelConfig.max_nodes``)
        and the pair was searched again 4 levels shallower (its results then have a
        smaller ``depth``).  This happens only where a ray meets a whole curve of the
        surface (lying in a planar face, or through a pole where 2**D subpatches touch), or
        passes within the padding of a great many subpatches (beside a pole, or along a
        patch collapsed onto a line).
    pairs : int
        Ray/patch pairs that reached the chip after culling.
    """

    ray: np.ndarray
    patch: np.ndarray
    u0: np.ndarray
    u1: np.ndarray
    v0: np.ndarray
    v1: np.ndarray
    t_in: np.ndarray
    t_out: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    nodes: np.ndarray
    subdivisions: np.ndarray
    results: np.ndarray
    reduced: np.ndarray
    pairs: int

    def __len__(self) -> int:
        return self.ray.shape[0]

    @property
    def u(self) -> np.ndarray:
        """(n,) float: centre of each result's u-interval."""
        return 0.5 * (self.u0 + self.u1)

    @property
    def v(self) -> np.ndarray:
        """(n,) float: centre of each result's v-interval."""
        return 0.5 * (self.v0 + self.v1)

    @property
    def t(self) -> np.ndarray:
        """(n,) float: centre of each result's t-interval."""
        return 0.5 * (self.t_in + self.t_out)


# ---------------------------------------------------------------------------------------
# Input checks


def check_patches(patches) -> np.ndarray:
    """Validate control points and return them as contiguous (P, 4, 4, 3) float64."""
    if isinstance(patches, PatchSet):
        return patches.control_points
    dt = getattr(patches, "dtype", None)
    if dt is not None and dt.kind in "bc":   # (numpy would drop the imaginary part)
        raise ValueError(f"patches must be a (P, 4, 4, 3) real array, got dtype {dt}")
    try:
        cp = np.asarray(patches, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"patches must be a (P, 4, 4, 3) float array: {exc}") from None
    if cp.ndim == 3 and cp.shape == (4, 4, 3):
        cp = cp[None]
    if cp.ndim != 4 or cp.shape[1:] != (4, 4, 3):
        raise ValueError(f"patches must have shape (P, 4, 4, 3), got {cp.shape}")
    if not np.all(np.isfinite(cp)):
        bad = int(np.argwhere(~np.isfinite(cp).all(axis=(1, 2, 3)))[0, 0])
        raise ValueError(f"patches contain NaN or inf (first in patch {bad})")
    return np.ascontiguousarray(cp)


def check_range(patches, origins) -> None:
    """Refuse coordinates outside the float64 range the chip's host arithmetic needs
    (``tolerances.COORDINATE_MAX``, ``PATCH_EXTENT_MIN``, ``COORDINATE_RANGE_MAX``).

    Parameters
    ----------
    patches : PatchSet or (P, 4, 4, 3) float
        Checked control points.
    origins : (R, 3) float
        Checked ray origins.

    Raises
    ------
    ValueError
        Saying which limit is passed, and by what.
    """
    if isinstance(patches, PatchSet):
        big, small = patches.coordinate_range
    else:
        big, small = coordinate_extremes(patches)
    o_big = _max_abs(origins)
    cmax = tolerances.COORDINATE_MAX
    if big > cmax:
        raise ValueError(f"a control point coordinate is {big:.3g}: beyond {cmax:.3g} "
                         f"(2**480) the chip's frame arithmetic overflows; scale the model")
    if o_big > cmax:
        raise ValueError(f"a ray origin coordinate is {o_big:.3g}: beyond {cmax:.3g} "
                         f"(2**480) the chip's frame arithmetic overflows")
    if small < tolerances.PATCH_EXTENT_MIN:
        raise ValueError(f"a patch is {small:.3g} across: below "
                         f"{tolerances.PATCH_EXTENT_MIN:.3g} (2**-900) its fixed-point grid "
                         f"unit overflows; scale the model")
    if max(big, o_big) > tolerances.COORDINATE_RANGE_MAX * small:
        raise ValueError(f"coordinates up to {max(big, o_big):.3g} against a patch "
                         f"{small:.3g} across: a range over 2**900, where the chip's "
                         f"fixed-point frame overflows")


@njit(**JIT)
def _max_abs(a):
    """Largest |entry| of ``a (n, 3)`` (0 for none)."""
    m = 0.0
    for r in range(a.shape[0]):
        for c in range(3):
            v = abs(a[r, c])
            if v > m:
                m = v
    return m


def check_rays(origins, directions):
    """Validate rays; return contiguous (R, 3) origins and *unit* directions.

    A direction that is already unit to rounding (``|d . d - 1| <= 12 u``) is kept as it
    is, bit for bit; any other is scaled by its largest component and divided by its
    length.  That makes the normalization idempotent: its own output (whose squared length
    is within 6 u of 1 for the length's 3 u and the division's u per component, and is
    computed within 3 u more) passes the test unchanged, so rays checked twice (``spans``
    then ``all_hits``) keep the exact direction that :func:`build_bvh` stored for its
    hull culling, which only takes a ray whose direction is that one bit for bit.

    Raises
    ------
    ValueError
        Wrong shapes, NaN or inf, a zero direction, or a direction whose length overflows.
    """
    for name, x in (("origins", origins), ("directions", directions)):
        if hasattr(x, "dtype") and x.dtype.kind in "bc":
            raise ValueError(f"{name} must be an (R, 3) real array, got dtype {x.dtype}")
    try:
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"origins and directions must be (R, 3) float arrays: {exc}") from None
    # (one ray as a (3,) vector; no rays as an empty list)
    if o.ndim == 1:
        o = o.reshape(0, 3) if o.size == 0 else o[None]
    if d.ndim == 1:
        d = d.reshape(0, 3) if d.size == 0 else d[None]
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"origins must have shape (R, 3), got {o.shape}")
    if d.shape != o.shape:
        if d.shape == (1, 3):
            d = np.broadcast_to(d, o.shape)
        else:
            raise ValueError(f"directions must have the shape of origins {o.shape}, got {d.shape}")
    o = np.ascontiguousarray(o)
    bad = _first_nonfinite(o)
    if bad >= 0:
        raise ValueError(f"origins contain NaN or inf (first at ray {bad})")
    if d.shape[0] > 1 and d.strides[0] == 0:
        # one direction for every ray: normalize it once
        du, bad, zero = _unit_rows(np.ascontiguousarray(d[:1]), 12.0 * UNIT_ROUNDOFF)
        du = np.repeat(du, o.shape[0], axis=0)
    else:
        du, bad, zero = _unit_rows(np.ascontiguousarray(d), 12.0 * UNIT_ROUNDOFF)
    if bad >= 0:
        raise ValueError(f"directions contain NaN or inf (first at ray {bad})")
    if zero >= 0:
        raise ValueError(f"direction of ray {zero} is zero")
    return o, du


@njit(**JIT)
def _first_nonfinite(a):
    """Index of the first row of ``a (n, 3)`` holding NaN or inf, or -1."""
    for r in range(a.shape[0]):
        for c in range(3):
            if not math.isfinite(a[r, c]):
                return r
    return -1


@njit(**JIT)
def _unit_rows(d, unit_tol):
    """:func:`check_rays`' normalization of ``d (n, 3)``, one pass.

    Returns (unit directions (n, 3), first row with NaN or inf or -1, first zero row or
    -1).  The sums run left to right, as numpy's ``(d * d).sum(axis=1)`` does, and without
    fused multiply-adds (numba is not given fastmath): the same bits as the array form.
    """
    n = d.shape[0]
    out = np.empty((n, 3))
    for r in range(n):
        a0, a1, a2 = d[r, 0], d[r, 1], d[r, 2]
        if not (math.isfinite(a0) and math.isfinite(a1) and math.isfinite(a2)):
            return out, r, -1
    for r in range(n):
        a0, a1, a2 = d[r, 0], d[r, 1], d[r, 2]
        # Normalize without overflow: scale by the largest component first
        big = max(abs(a0), abs(a1), abs(a2))
        if big == 0.0:
            return out, -1, r
        if abs((a0 * a0 + a1 * a1) + a2 * a2 - 1.0) <= unit_tol:
            out[r, 0] = a0
            out[r, 1] = a1
            out[r, 2] = a2
        else:
            b0, b1, b2 = a0 / big, a1 / big, a2 / big
            ln = math.sqrt((b0 * b0 + b1 * b1) + b2 * b2)
            out[r, 0] = b0 / ln
            out[r, 1] = b1 / ln
            out[r, 2] = b2 / ln
    return out, -1, -1


# ---------------------------------------------------------------------------------------
# Culling: a bounding volume hierarchy over the patches' control-point boxes


@dataclass(frozen=True)
class Bvh:
    """Flattened BVH over patch boxes.

    Attributes
    ----------
    lo, hi : (N, 3) float
        Node boxes.
    child : (N,) int
        Index of the first child (the second is ``child + 1``); -1 for a leaf.
    start, count : (N,) int
        A leaf's range in ``order``.
    order : (P,) int
        Patch indices in leaf order.
    """

    lo: np.ndarray
    hi: np.ndarray
    child: np.ndarray
    start: np.ndarray
    count: np.ndarray
    order: np.ndarray
    boxes: np.ndarray = None
    hulls: tuple = None

    def cull_arrays(self):
        """What the compiled culling takes: the node arrays, the patch boxes (P, 2, 3), and
        for :func:`build_bvh`'s ``direction`` (empty arrays without one) ``(direction (3,),
        axes (2, 3), centre (3,), hull vertices (P, 17, 2), hull counts (P,), hull
        rectangles (P, 5), bin grid origin (2,), bins per unit (2,), bins (2,) int, bin
        starts (B + 1,) int, binned patches (K,) int)``."""
        hulls = self.hulls
        if hulls is None:
            hulls = (np.zeros(3), np.zeros((2, 3)), np.zeros(3), np.zeros((0, 17, 2)),
                     np.zeros(0, np.int64), np.zeros((0, 5)), np.zeros(2), np.zeros(2),
                     np.zeros(2, np.int64),
                     np.zeros(1, np.int64), np.zeros(0, np.int64))
        return (self.lo, self.hi, self.child, self.start, self.count, self.order,
                self.boxes) + tuple(hulls)


@njit(**JIT)
def _build_bvh(plo, phi, leaf_size):
    # Median split on the widest axis of the box centres, breadth-first into flat arrays
    p = plo.shape[0]
    cap = 2 * p + 1
    lo = np.empty((cap, 3))
    hi = np.empty((cap, 3))
    child = np.full(cap, -1, np.int64)
    start = np.zeros(cap, np.int64)
    count = np.zeros(cap, np.int64)
    order = np.arange(p)
    cen = 0.5 * (plo + phi)
    start[0] = 0
    count[0] = p
    n_nodes = 1
    todo = np.empty(cap, np.int64)
    todo[0] = 0
    nt = 1
    while nt > 0:
        nt -= 1
        k = todo[nt]
        s = start[k]
        c = count[k]
        for ax in range(3):
            lo[k, ax] = np.inf
            hi[k, ax] = -np.inf
        for x in range(s, s + c):
            i = order[x]
            for ax in range(3):
                if plo[i, ax] < lo[k, ax]:
                    lo[k, ax] = plo[i, ax]
                if phi[i, ax] > hi[k, ax]:
                    hi[k, ax] = phi[i, ax]
        if c <= leaf_size:
            continue
        # Widest axis of the centres
        best = 0
        width = -1.0
        for ax in range(3):
            cmin = np.inf
            cmax = -np.inf
            for x in range(s, s + c):
                v = cen[order[x], ax]
                cmin = min(cmin, v)
                cmax = max(cmax, v)
            if cmax - cmin > width:
                width = cmax - cmin
                best = ax
        seg = order[s:s + c].copy()
        keys = cen[seg, best]
        # Stable sort keeps the build deterministic for equal centres
        idx = np.argsort(keys, kind="mergesort")
        order[s:s + c] = seg[idx]
        half = c // 2
        left = n_nodes
        n_nodes += 2
        child[k] = left
        start[left] = s
        count[left] = half
        start[left + 1] = s + half
        count[left + 1] = c - half
        todo[nt] = left
        todo[nt + 1] = left + 1
        nt += 2
    return lo[:n_nodes], hi[:n_nodes], child[:n_nodes], start[:n_nodes], count[:n_nodes], order


@njit(**JIT)
def _projected_hulls(cps, axes, centre):
    """Per patch, the convex hull of its control points projected on the plane of
    ``axes`` (2, 3) about ``centre`` (3,): counter-clockwise vertices (P, 17, 2) (the
    first repeated after the last), their counts (P,) (below 3: no hull, no culling), and
    the hull's rectangle (P, 5): ``lo_a, lo_b, hi_a, hi_b`` padded by ``_RECT_PAD``
    u of the vertices' largest ``|a| + |b|``, which is the fifth column (see
    :func:`_in_hull`).

    Andrew's monotone chain on the 16 projected points; a point on a hull edge (or within
    rounding of it) is dropped, which the culling's padding covers.
    """
    n_p = cps.shape[0]
    out = np.zeros((n_p, 17, 2))
    cnt = np.zeros(n_p, np.int64)
    rect = np.zeros((n_p, 5))
    xy = np.empty((16, 2))
    ch = np.empty((33, 2))
    for k in range(n_p):
        # Project, then sort by (x, y) (insertion sort: 16 points)
        for i in range(4):
            for j in range(4):
                r0 = cps[k, i, j, 0] - centre[0]
                r1 = cps[k, i, j, 1] - centre[1]
                r2 = cps[k, i, j, 2] - centre[2]
                xy[4 * i + j, 0] = axes[0, 0] * r0 + axes[0, 1] * r1 + axes[0, 2] * r2
                xy[4 * i + j, 1] = axes[1, 0] * r0 + axes[1, 1] * r1 + axes[1, 2] * r2
        for x in range(1, 16):
            a0 = xy[x, 0]
            a1 = xy[x, 1]
            y = x
            while y > 0 and (xy[y - 1, 0] > a0 or (xy[y - 1, 0] == a0 and xy[y - 1, 1] > a1)):
                xy[y, 0] = xy[y - 1, 0]
                xy[y, 1] = xy[y - 1, 1]
                y -= 1
            xy[y, 0] = a0
            xy[y, 1] = a1
        # Lower hull, then upper hull
        m = 0
        for half in range(2):
            base = m
            for x in range(16):
                i = x if half == 0 else 15 - x
                while m >= base + 2 and ((ch[m - 1, 0] - ch[m - 2, 0]) * (xy[i, 1] - ch[m - 2, 1])
                                         - (ch[m - 1, 1] - ch[m - 2, 1]) * (xy[i, 0] - ch[m - 2, 0])) <= 0.0:
                    m -= 1
                ch[m, 0] = xy[i, 0]
                ch[m, 1] = xy[i, 1]
                m += 1
            m -= 1   # the last point starts the other half
            if half == 0:
                base = m
        if m >= 3:
            big = 0.0
            lo0 = lo1 = np.inf
            hi0 = hi1 = -np.inf
            for x in range(m):
                out[k, x, 0] = ch[x, 0]
                out[k, x, 1] = ch[x, 1]
                big = max(big, abs(ch[x, 0]) + abs(ch[x, 1]))
                lo0 = min(lo0, ch[x, 0])
                lo1 = min(lo1, ch[x, 1])
                hi0 = max(hi0, ch[x, 0])
                hi1 = max(hi1, ch[x, 1])
            out[k, m, 0] = ch[0, 0]
            out[k, m, 1] = ch[0, 1]
            cnt[k] = m
            pad = _RECT_PAD * 2.0 ** -53 * big
            rect[k, 0] = lo0 - pad
            rect[k, 1] = lo1 - pad
            rect[k, 2] = hi0 + pad
            rect[k, 3] = hi1 + pad
            rect[k, 4] = big
    return out, cnt, rect


@njit(**CALL)
def _in_hull(hx, hn, hr, p, pa, pb):
    """Whether plane point (pa, pb) lies in patch p's projected hull, padded outwards by
    16 u of the coordinates' magnitude (the rounding of both projections and of the edge
    tests), and in the hull's padded rectangle ``hr[p]`` (:func:`_projected_hulls`; it
    only cuts off the padding's spikes at very sharp vertices, and makes the rectangle,
    which the bins are built from, hold every point that passes); True where the patch
    has no hull."""
    m = hn[p]
    if m < 3:
        return True
    if pa < hr[p, 0] or pb < hr[p, 1] or pa > hr[p, 2] or pb > hr[p, 3]:
        return False
    big = max(abs(pa) + abs(pb), hr[p, 4])
    pad = 16.0 * 2.0 ** -53 * big
    for x in range(m):
        ex = hx[p, x + 1, 0] - hx[p, x, 0]
        ey = hx[p, x + 1, 1] - hx[p, x, 1]
        cross = ex * (pb - hx[p, x, 1]) - ey * (pa - hx[p, x, 0])
        if cross < -pad * (abs(ex) + abs(ey)):
            return False
    return True


def _control_point_boxes(cp):
    """Per patch the min and max corner of its control points: ((P, 3), (P, 3))."""
    # (over a (P, 3, 16) copy: numpy reduces the middle axes of (P, 4, 4, 3) ~3x slower)
    per_patch = np.ascontiguousarray(cp.reshape(-1, 16, 3).transpose(0, 2, 1))
    return per_patch.min(axis=2), per_patch.max(axis=2)


def build_bvh(patches, direction=None) -> Bvh:
    """BVH over the control-point boxes of ``patches`` ((P, 4, 4, 3) float).

    The box of a Bezier patch's control points contains the patch (convex hull property).
    With ``direction`` ((3,) float), the BVH also holds each patch's control-point hull
    projected along it: a ray with exactly that (normalized) direction whose line misses a
    patch's projected hull cannot meet the patch, and its pair is culled before the chip.
    For a grid of parallel rays (mass properties) this drops the pairs that a curved
    patch's loose 3D box lets through (about 3x fewer pairs on surfaces of revolution).
    """
    cp = check_patches(patches)
    plo, phi = _control_point_boxes(cp)
    hulls = None
    if direction is not None:
        # Normalized exactly as check_rays normalizes the rays' directions
        _, d = check_rays(np.zeros((1, 3)), np.asarray(direction, float).reshape(1, 3))
        d = d[0]
        helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(d, helper)
        e1 /= np.linalg.norm(e1)
        axes = np.ascontiguousarray(np.array([e1, np.cross(d, e1)]))
        centre = 0.5 * (plo.min(axis=0) + phi.max(axis=0)) if cp.shape[0] else np.zeros(3)
        hx, hn, hr = _projected_hulls(cp, axes, centre)
        hulls = (np.ascontiguousarray(d), axes, centre, hx, hn, hr) + _bin_hulls(hn, hr)
    boxes = np.ascontiguousarray(np.stack([plo, phi], axis=1))
    if cp.shape[0] == 0:
        z = np.zeros((0, 3))
        e = np.zeros(0, np.int64)
        return Bvh(z, z, e, e, e, e, boxes, hulls)
    return Bvh(*_build_bvh(plo, phi, _LEAF_SIZE), boxes, hulls)


def _bin_hulls(hn, hr):
    """A uniform grid of bins over the projected hulls, each listing (in patch order) the
    patches whose padded hull rectangle ``hr`` (:func:`_projected_hulls`) overlaps it;
    about ``_BINS_PER_PATCH`` bins per patch.  Patches without a hull (hn < 3) go in
    every bin.  A rectangle's bin range is computed from its corners with the very
    operations :func:`_cull` uses for a ray's point, which are monotone, so every point
    in the rectangle falls in one of its bins.

    Returns ``(origin (2,), bins per unit (2,), bins (2,) int, starts (B + 1,) int,
    patches (K,) int)``; bin (i, j) is ``i * bins[1] + j``.
    """
    n_p = hn.shape[0]
    ok = hn >= 3
    if n_p == 0 or not ok.any():
        return (np.zeros(2), np.zeros(2), np.zeros(2, np.int64), np.zeros(1, np.int64),
                np.zeros(0, np.int64))
    rlo = hr[ok, 0:2]
    rhi = hr[ok, 2:4]
    glo, ghi = rlo.min(axis=0), rhi.max(axis=0)
    ext = np.maximum(ghi - glo, 1e-300)
    side = max(1, int(round(math.sqrt(_BINS_PER_PATCH * n_p))))
    nb = np.maximum(1, np.round(side * ext / ext.max())).astype(np.int64)
    per = nb / ext
    lo_all = np.zeros((n_p, 2), np.int64)
    hi_all = np.tile(nb - 1, (n_p, 1))
    # ((x - origin) * per, truncated: as _cull bins a ray's point)
    lo_all[ok] = np.clip(((rlo - glo) * per).astype(np.int64), 0, nb - 1)
    hi_all[ok] = np.clip(((rhi - glo) * per).astype(np.int64), 0, nb - 1)
    # Every (bin, patch) of the patches' bin ranges, then sorted by bin, then patch
    size = hi_all - lo_all + 1
    count = size[:, 0] * size[:, 1]
    k = np.repeat(np.arange(n_p), count)
    t = np.arange(k.size) - np.repeat(np.cumsum(count) - count, count)
    b = (lo_all[k, 0] + t // size[k, 1]) * nb[1] + lo_all[k, 1] + t % size[k, 1]
    # (k ascends already: a stable sort by bin keeps each bin's patches in order)
    order = np.argsort(b, kind="stable")
    counts = np.bincount(b, minlength=int(nb[0] * nb[1]))
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return (glo.astype(float), per.astype(float), nb, starts,
            np.ascontiguousarray(k[order].astype(np.int64)))


@njit(**INLINE)
def _slab_hit(l0, l1, l2, h0, h1, h2, o0, o1, o2, d0, d1, d2, i0, i1, i2, widen):
    """Whether the ray meets the box ``(l, h)``: :func:`solidray.kernel._chip.slab_scalars`."""
    t0, t1 = slab_scalars(l0, l1, l2, h0, h1, h2, o0, o1, o2, d0, d1, d2, i0, i1, i2, widen)
    return t0 <= t1


@njit(**JIT)
def _cull(cps, blo, bhi, bchild, bstart, bcount, border, pbox, hdir, haxes, hcen, hx, hn,
          hr, glo, gper, gnb, gstart, gitems, origins, dirs, r0, r1):
    """Ray/patch pairs whose control-point boxes the rays of ``r0 .. r1`` meet, and, for a
    ray along the hull direction of :meth:`Bvh.cull_arrays`, whose projected control-point
    hulls it meets too.

    A ray along the hull direction takes its candidates from the hulls' bin grid (its
    point on their plane falls in one bin), any other ray from the BVH.  Returns
    ``(pair_ray, pair_patch)``, in ray order and, per ray, in bin (patch) or BVH leaf
    order; the pairs, not their order, decide what the chip returns, since results are
    sorted per ray.
    """
    cap = max(16, 4 * (r1 - r0))
    pairs = np.empty((cap, 2), np.int64)
    n = 0
    widen = slab_widen()
    node_stack = np.empty(128, np.int64)
    cand = np.empty(cps.shape[0], np.int64)   # a patch is at most once in a bin or a leaf
    if blo.shape[0] == 0:
        return pairs[:0, 0].copy(), pairs[:0, 1].copy()
    binned = gstart.shape[0] > 1
    for r in range(r0, r1):
        o0 = origins[r, 0]
        o1 = origins[r, 1]
        o2 = origins[r, 2]
        d0 = dirs[r, 0]
        d1 = dirs[r, 1]
        d2 = dirs[r, 2]
        i0 = 1.0 / d0 if d0 != 0.0 else 0.0
        i1 = 1.0 / d1 if d1 != 0.0 else 0.0
        i2 = 1.0 / d2 if d2 != 0.0 else 0.0
        # Along the hull direction: the ray's point on the hulls' plane, and its bin
        along = (hn.shape[0] > 0 and d0 == hdir[0] and d1 == hdir[1] and d2 == hdir[2])
        if along:
            q0 = o0 - hcen[0]
            q1 = o1 - hcen[1]
            q2 = o2 - hcen[2]
            pa = haxes[0, 0] * q0 + haxes[0, 1] * q1 + haxes[0, 2] * q2
            pb = haxes[1, 0] * q0 + haxes[1, 1] * q1 + haxes[1, 2] * q2
            fa = (pa - glo[0]) * gper[0]
            fb = (pb - glo[1]) * gper[1]
            # (a point off the grid, which only a patch without a hull could be met by,
            # takes the BVH)
            grid = binned and fa >= 0.0 and fb >= 0.0 and fa < gnb[0] and fb < gnb[1]
        else:
            pa = pb = fa = fb = 0.0
            grid = False
        # Candidates: the ray's bin, or the leaves of the BVH whose boxes it meets
        nc = 0
        if grid:
            b = np.int64(fa) * gnb[1] + np.int64(fb)
            for x in range(gstart[b], gstart[b + 1]):
                cand[nc] = gitems[x]
                nc += 1
        else:
            ns = 1
            node_stack[0] = 0
            while ns > 0:
                ns -= 1
                k = node_stack[ns]
                if not _slab_hit(blo[k, 0], blo[k, 1], blo[k, 2], bhi[k, 0], bhi[k, 1],
                                 bhi[k, 2], o0, o1, o2, d0, d1, d2, i0, i1, i2, widen):
                    continue
                if bchild[k] >= 0:
                    if ns + 2 > node_stack.shape[0]:
                        wider = np.empty(2 * node_stack.shape[0], np.int64)
                        wider[:ns] = node_stack[:ns]
                        node_stack = wider
                    node_stack[ns] = bchild[k] + 1
                    node_stack[ns + 1] = bchild[k]
                    ns += 2
                    continue
                for x in range(bstart[k], bstart[k] + bcount[k]):
                    cand[nc] = border[x]
                    nc += 1
        # Keep those whose hull (along the direction) and box the ray meets
        for y in range(nc):
            p = cand[y]
            if along and not _in_hull(hx, hn, hr, p, pa, pb):
                continue
            if not _slab_hit(pbox[p, 0, 0], pbox[p, 0, 1], pbox[p, 0, 2], pbox[p, 1, 0],
                             pbox[p, 1, 1], pbox[p, 1, 2], o0, o1, o2, d0, d1, d2, i0, i1,
                             i2, widen):
                continue
            if n == cap:
                cap *= 2
                pairs = grown(pairs, n, cap)
            pairs[n, 0] = r
            pairs[n, 1] = p
            n += 1
    return pairs[:n, 0].copy(), pairs[:n, 1].copy()


@njit(**JIT)
def _search_scalar(cps, pair_ray, pair_patch, todo, origins, dirs, world_frame, bits, guard,
                   max_depth, stage_length, stages, accuracy, nearest, max_results, max_nodes):
    """The chip's own search (:func:`_chip.intersect_pair`) for the pairs ``todo``.

    A pair with more than ``max_results`` results, or that tests more than ``max_nodes``
    boxes, is searched again 4 levels shallower,
    each time (counted in column 3 of ``counts``); nearest mode needs room for one.
    Returns rows as :func:`solidray.kernel._lanes.search_pairs` (pair, iu, iv, depth) and
    (t_in, t_out, normal), and per-pair counts (nodes, subdivisions, results, reductions).
    """
    n_pairs = pair_ray.shape[0]
    counts = np.zeros((n_pairs, 4), np.int64)
    cap = max(16, 2 * todo.shape[0])
    out_i = np.empty((cap, 4), np.int64)
    out_f = np.empty((cap, 5))
    n_out = 0
    ws = workspace(max_depth)
    r_cap = 1 if nearest else max_results
    res_i = np.empty((r_cap, 3), np.int64)
    res_f = np.empty((r_cap, 5))
    for x in todo:
        r = pair_ray[x]
        depth = max_depth
        while True:
            nres, nodes, subs = intersect_pair(
                cps[pair_patch[x]], origins[r], dirs[r], world_frame, bits, guard, depth,
                min(stage_length, depth), stages, accuracy, nearest, ws, res_i, res_f,
                max_nodes)
            counts[x, 0] += nodes
            counts[x, 1] += subs
            if nres <= r_cap or depth == 1:
                break
            depth = max(1, depth - 4)
            counts[x, 3] += 1
        counts[x, 2] = nres
        if n_out + nres > cap:
            cap = 2 * (n_out + nres)
            out_i = grown(out_i, n_out, cap)
            out_f = grown(out_f, n_out, cap)
        for y in range(nres):
            out_i[n_out, 0] = x
            out_i[n_out, 1] = res_i[y, 0]
            out_i[n_out, 2] = res_i[y, 1]
            out_i[n_out, 3] = res_i[y, 2]
            for c in range(5):
                out_f[n_out, c] = res_f[y, c]
            n_out += 1
    return out_i[:n_out], out_f[:n_out], counts


#: Runs of results up to this long are sorted by insertion.
_SHORT_RUN = 16


@njit(**INLINE)
def _before(ki, kf, a, b):
    """Result a sorts before result b: by (t_in, patch, u0, v0, depth)."""
    if kf[a, 0] != kf[b, 0]:
        return kf[a, 0] < kf[b, 0]
    if ki[a] != ki[b]:
        return ki[a] < ki[b]
    if kf[a, 1] != kf[b, 1]:
        return kf[a, 1] < kf[b, 1]
    if kf[a, 2] != kf[b, 2]:
        return kf[a, 2] < kf[b, 2]
    return kf[a, 3] < kf[b, 3]


@njit(**INLINE)
def _insertion_sort(idx, ki, kf, lo, hi):
    """Stable sort of a short run ``idx[lo:hi]`` by :func:`_before`."""
    for x in range(lo + 1, hi):
        v = idx[x]
        y = x
        while y > lo and _before(ki, kf, v, idx[y - 1]):
            idx[y] = idx[y - 1]
            y -= 1
        idx[y] = v


@njit(**JIT)
def _merge_sort(idx, tmp, ki, kf, lo, hi):
    """Stable sort of ``idx[lo:hi]`` by :func:`_before` (insertion sort on short runs)."""
    if hi - lo <= _SHORT_RUN:
        _insertion_sort(idx, ki, kf, lo, hi)
        return
    mid = (lo + hi) // 2
    _merge_sort(idx, tmp, ki, kf, lo, mid)
    _merge_sort(idx, tmp, ki, kf, mid, hi)
    a = lo
    b = mid
    for x in range(lo, hi):
        if b >= hi or (a < mid and not _before(ki, kf, idx[b], idx[a])):
            tmp[x] = idx[a]
            a += 1
        else:
            tmp[x] = idx[b]
            b += 1
    for x in range(lo, hi):
        idx[x] = tmp[x]


@njit(**JIT)
def _cast_chunk(cps, blo, bhi, bchild, bstart, bcount, border, pbox, hdir, haxes, hcen, hx,
                hn, hr, glo, gper, gnb, gstart, gitems, origins, dirs, r0, r1,
                world_frame, bits, guard, max_depth, stage_length, stages, accuracy, nearest,
                max_results, max_nodes, shared, qv, gv, kb, st_q):
    """Every result of the rays ``r0 .. r1``, sorted by (ray, t_in, patch, u0, v0, depth).

    Culls pairs (:func:`_cull`), runs the chip on them (eight lanes at a time in all mode,
    :func:`solidray.kernel._lanes.search_pairs`; pairs that overflow there, and nearest
    mode, by :func:`_search_scalar`), and sorts.  Returns rows (ray, patch, iu, iv, depth)
    and (t_in, t_out, normal), per-ray counts (nodes, subdivisions, results, reductions)
    and the number of pairs.  ``shared``: every ray has the same direction (each patch is
    then prescaled once per call, with the same bits); ``qv, gv, kb, st_q``: the lanes'
    workspace (:func:`solidray.kernel._lanes.lane_workspace`).
    """
    pair_ray, pair_patch = _cull(cps, blo, bhi, bchild, bstart, bcount, border, pbox, hdir,
                                 haxes, hcen, hx, hn, hr, glo, gper, gnb, gstart, gitems,
                                 origins, dirs, r0, r1)
    n_pairs = pair_ray.shape[0]
    counts = np.zeros((n_pairs, 4), np.int64)
    if nearest:
        ri, rf, counts = _search_scalar(cps, pair_ray, pair_patch, np.arange(n_pairs), origins,
                                        dirs, world_frame, bits, guard, max_depth,
                                        stage_length, stages, accuracy, nearest, max_results,
                                        max_nodes)
    else:
        ri, rf, c3, overflow = search_pairs(cps, pair_patch, pair_ray, origins, dirs,
                                            world_frame, bits, guard, max_depth, stage_length,
                                            stages, accuracy, max_results, max_nodes, qv, gv,
                                            kb, st_q, shared)
        counts[:, :3] = c3
        todo = np.nonzero(overflow)[0]
        if todo.shape[0] > 0:
            si, sf, sc = _search_scalar(cps, pair_ray, pair_patch, todo, origins, dirs,
                                        world_frame, bits, guard, max_depth, stage_length,
                                        stages, accuracy, nearest, max_results, max_nodes)
            for x in todo:
                counts[x] = sc[x]
            ri = np.concatenate((ri, si))
            rf = np.concatenate((rf, sf))
    # Per-ray counters
    nr = r1 - r0
    cnt = np.zeros((nr, 4), np.int64)
    for x in range(n_pairs):
        for c in range(4):
            cnt[pair_ray[x] - r0, c] += counts[x, c]
    # Sort: bucket by ray (stable), then by (t_in, patch, u0, v0, depth) within each ray
    n = ri.shape[0]
    ki = np.empty(n, np.int64)
    kf = np.empty((n, 4))
    start = np.zeros(nr + 1, np.int64)
    for y in range(n):
        x = ri[y, 0]
        size = np.ldexp(1.0, -ri[y, 3])
        ki[y] = pair_patch[x]
        kf[y, 0] = rf[y, 0]
        kf[y, 1] = ri[y, 1] * size
        kf[y, 2] = ri[y, 2] * size
        kf[y, 3] = ri[y, 3]
        start[pair_ray[x] - r0 + 1] += 1
    for r in range(nr):
        start[r + 1] += start[r]
    fill = start[:nr].copy()
    idx = np.empty(n, np.int64)
    for y in range(n):
        r = pair_ray[ri[y, 0]] - r0
        idx[fill[r]] = y
        fill[r] += 1
    tmp = np.empty(n, np.int64)
    for r in range(nr):
        # (most rays have a few results: sorted in place, without a call per ray)
        if start[r + 1] - start[r] > _SHORT_RUN:
            _merge_sort(idx, tmp, ki, kf, start[r], start[r + 1])
        elif start[r + 1] - start[r] > 1:
            _insertion_sort(idx, ki, kf, start[r], start[r + 1])
    out_i = np.empty((n, 5), np.int64)
    out_f = np.empty((n, 5))
    for z in range(n):
        y = idx[z]
        x = ri[y, 0]
        out_i[z, 0] = pair_ray[x]
        out_i[z, 1] = pair_patch[x]
        out_i[z, 2] = ri[y, 1]
        out_i[z, 3] = ri[y, 2]
        out_i[z, 4] = ri[y, 3]
        for c in range(5):
            out_f[z, c] = rf[y, c]
    return out_i, out_f, cnt, n_pairs


#: The most worker threads a call accepts.  The output never depends on the count, and
#: the work is cut into blocks of a fixed minimum size whatever it is, so more threads
#: than cores only idle; but each is an OS thread with its own stack, and a count far
#: beyond any machine's cores (``--threads 100000``) is a typing error, refused.
THREADS_MAX = 1024


def _n_threads(threads):
    """The thread count to use: ``threads``, or every core for None (a ValueError unless
    an integer from 1 to :data:`THREADS_MAX`)."""
    if threads is None:
        threads = os.cpu_count() or 1
    if not isinstance(threads, (int, np.integer)) or isinstance(threads, bool) or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    if threads > THREADS_MAX:
        raise ValueError(f"threads must be at most {THREADS_MAX}, got {threads}")
    return int(threads)


def all_hits(patches, origins, directions, config: KernelConfig | None = None, *,
             bvh: Bvh | None = None, threads: int | None = None, chunk: int = 256) -> Hits:
    """Every result subpatch of every ray against every patch.

    Parameters
    ----------
    patches : (P, 4, 4, 3) float or PatchSet
        Control points ``[i_u, j_v, xyz]``.
    origins : (R, 3) float
    directions : (R, 3) float
        Need not be unit length; t is reported along the unit direction.
    config : KernelConfig, optional
        The chip's parameters (default ``KernelConfig()``: L = 24, D = 21, all mode).
    bvh : Bvh, optional
        A prebuilt :func:`build_bvh` of the same patches, to reuse across calls.
    threads : int, optional
        Worker threads (default: all cores).  The output does not depend on it.
    chunk : int
        Rays per compiled call.

    Returns
    -------
    Hits
        Flat arrays sorted by (ray, t_in, patch, u0, v0, depth).  In nearest mode each
        ray/patch pair contributes at most its nearest result.
    """
    cfg = KernelConfig() if config is None else config
    if not isinstance(cfg, KernelConfig):
        raise ValueError(f"config must be a KernelConfig, got {type(cfg).__name__}")
    cp = check_patches(patches)
    o, d = check_rays(origins, directions)
    check_range(patches if isinstance(patches, PatchSet) else cp, o)
    if not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    tree = build_bvh(cp) if bvh is None else _checked_bvh(bvh, cp)
    nr = o.shape[0]
    arrays = tree.cull_arrays()
    acc = 0.0 if cfg.accuracy is None else cfg.accuracy
    bounds = [(s, min(s + chunk, nr)) for s in range(0, nr, chunk)]
    shared = _shared_direction(d)

    def run(b):
        return _cast_chunk(cp, *arrays,
                           o, d, b[0], b[1], cfg.frame == "world", cfg.bits, cfg.guard_bits,
                           cfg.max_depth, cfg.stage_length, cfg.stages, acc, cfg.nearest,
                           cfg.max_results, cfg.max_nodes, shared, *lane_workspace(cfg))

    nt = min(_n_threads(threads), max(1, len(bounds)))
    if nt == 1:
        return _gather([run(b) for b in bounds], bounds, nr, 1, map)
    with ThreadPoolExecutor(nt) as pool:
        parts = list(pool.map(run, bounds))
        return _gather(parts, bounds, nr, nt, pool.map)


def _checked_bvh(bvh, cp) -> "Bvh":
    """``bvh`` if it was built for the control points ``cp`` (their boxes, bit for bit),
    else a ValueError: a BVH of other patches, even as many, culls the wrong pairs.  The
    comparison is remembered for the array ``cp`` is (a caster calls with the same one
    block after block), so it costs one pass over the boxes per patch set."""
    if not isinstance(bvh, Bvh):
        raise ValueError(f"bvh must be a Bvh from build_bvh, got {type(bvh).__name__}")
    if bvh.order.shape[0] != cp.shape[0]:
        raise ValueError("bvh was built for a different patch set")
    key = (id(cp), cp.__array_interface__["data"][0], cp.shape)
    if getattr(bvh, "_checked", None) == key:
        return bvh
    lo, hi = _control_point_boxes(cp)
    if not (np.array_equal(lo, bvh.boxes[:, 0]) and np.array_equal(hi, bvh.boxes[:, 1])):
        raise ValueError("bvh was built for a different patch set")
    object.__setattr__(bvh, "_checked", key)
    return bvh


def _shared_direction(d) -> bool:
    """Whether every row of ``d (R, 3)`` is the first, bit for bit (parallel rays, a
    mass-properties grid: each patch's prescale is then shared; compared as bits, since
    -0.0 == 0.0 but the two can give frames differing in the sign of a zero)."""
    if d.shape[0] == 0:
        return False
    bits = np.ascontiguousarray(d).view(np.int64)
    return bool((bits == bits[0]).all())


def _gather(parts, bounds, nr, nt, mapper) -> Hits:
    """The chunks' rows as Hits' columns.  Chunks are sorted within and follow each other
    in ray order, so each is copied to its offset in the output: ``nt`` tasks of
    contiguous chunks (about equal rows each) run through ``mapper``, each a compiled,
    GIL-free copy per chunk (the copies write disjoint rows: any split gives the same
    bits)."""
    sizes = np.array([p[0].shape[0] for p in parts], np.int64)
    off = np.zeros(len(parts) + 1, np.int64)
    np.cumsum(sizes, out=off[1:])
    n = int(off[-1])
    ray = np.empty(n, np.int64)
    patch = np.empty(n, np.int64)
    depth = np.empty(n, np.int64)
    uv = np.empty((4, n))
    tt = np.empty((2, n))
    normal = np.empty((n, 3))
    cnt = np.zeros((4, nr), np.int64)
    # Split the chunks into nt runs of about n / nt rows (plus one per ray, for counters);
    # the cuts are nondecreasing (searchsorted on a cumulative sum)
    cuts = [0, len(parts)]
    if len(parts) > 1 and nt > 1:
        load = np.cumsum(sizes + np.array([b[1] - b[0] for b in bounds], np.int64))
        cuts[1:1] = [int(np.searchsorted(load, load[-1] * k / nt)) + 1 for k in range(1, nt)]

    def copy(k):
        for c in range(cuts[k], cuts[k + 1]):
            oi, of, cc, _ = parts[c]
            _columns(oi, of, cc, off[c], bounds[c][0], ray, patch, depth, uv, tt, normal, cnt)

    list(mapper(copy, range(len(cuts) - 1)))
    return Hits(ray=ray, patch=patch, u0=uv[0], u1=uv[1], v0=uv[2], v1=uv[3], t_in=tt[0],
                t_out=tt[1], depth=depth, normal=normal, nodes=cnt[0], subdivisions=cnt[1],
                results=cnt[2], reduced=cnt[3], pairs=int(sum(p[3] for p in parts)))


@njit(**JIT)
def _columns(oi, of, cc, y0, r0, ray, patch, depth, uv, tt, normal, cnt):
    """Copy one chunk's result rows ``oi (k, 5) int, of (k, 5) float`` to Hits' columns
    from row ``y0`` (ray, patch, depth (n,) int, (u0, u1, v0, v1) (4, n), (t_in, t_out)
    (2, n), normal (n, 3)) and its per-ray counters ``cc (m, 4)`` to ``cnt (4, R)`` from
    ray ``r0``; the parameter box of a result at depth k and index (iu, iv) is
    ``[iu, iu + 1] 2**-k`` by ``[iv, iv + 1] 2**-k``."""
    for x in range(oi.shape[0]):
        y = y0 + x
        size = math.ldexp(1.0, -oi[x, 4])
        ray[y] = oi[x, 0]
        patch[y] = oi[x, 1]
        depth[y] = oi[x, 4]
        u0 = oi[x, 2] * size
        v0 = oi[x, 3] * size
        uv[0, y] = u0
        uv[1, y] = u0 + size
        uv[2, y] = v0
        uv[3, y] = v0 + size
        tt[0, y] = of[x, 0]
        tt[1, y] = of[x, 1]
        for c in range(3):
            normal[y, c] = of[x, 2 + c]
    for r in range(cc.shape[0]):
        for c in range(4):
            cnt[c, r0 + r] = cc[r, c]
