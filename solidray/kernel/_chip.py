"""The chip's datapath as compiled free functions on raw arrays.

Everything here is ``@njit`` and takes plain arrays and numbers: numba freezes globals,
so tolerances and configuration arrive as arguments.  The public, checked interface is
in :mod:`solidray.kernel.api`; the rounding model is documented in
:mod:`solidray.kernel` (package docstring) and enforced by :func:`pad_table`.

Array layouts
-------------
* control points in the chip: ``(3, 4, 4) int64``, coordinate-major, ``q[c, i_u, j_v]``;
* the 7 x 7 grid of a split: ``(3, 7, 7) int64``; quadrant (a, b) is
  ``grid[:, 3a:3a+4, 3b:3b+4]`` (a = upper half in u, b = upper half in v);
* a box: ``(2, 3) float64``, rows lo and hi, in grid units (exact integers).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

JIT = dict(cache=True, nogil=True, error_model="numpy")
#: The small pieces called once per node are inlined into their callers at numba's level:
#: a call passes every array as a struct and costs more than their work.  The pieces
#: called once per pair or per result are plain calls (``CALL``) taking whole arrays: an
#: inlined function's array arguments become new references, whose counting numba cannot
#: prune across the callee's loops and branches, and in the per-pair setup that was ~58
#: NRT_incref/decref pairs per pair (counted with gdb on 500 pairs), about half the time
#: of a shallow search.  A call from a function that has numba's runtime still increfs and
#: decrefs every array argument around the call (seen in the LLVM IR: 25 pairs around each
#: per-pair call in the lanes' loop), so the hot loops themselves run without it
#: (``_lanes._steps``), and their calls count nothing.
INLINE = dict(JIT, inline="always")
#: Per-pair pieces that allocate nothing also leave numba's runtime out (no reference
#: counting at all for their array arguments).
CALL = dict(JIT, _nrt=False)

# Stack entries beyond 3 D + 1 are never needed (each pop pushes at most 4 children).
# Result rows (iu, iv, depth) and (t_in, t_out, nx, ny, nz) go to an int and a float table.


@njit(**CALL)
def ray_frame(dirs, r, frame):
    """Right-handed orthonormal frame whose third row is a unit direction.

    Parameters
    ----------
    dirs : (R, 3) float
        Unit directions; ``dirs[r]`` is used.
    frame : (3, 3) float
        Output, rows e1, e2, e3 with e1 x e2 = e3 = d.
    """
    d0 = dirs[r, 0]
    d1 = dirs[r, 1]
    d2 = dirs[r, 2]
    # Compute a helper axis far from d (Duff et al. 2017, branchless ONB).
    sign = 1.0 if d2 >= 0.0 else -1.0
    a = -1.0 / (sign + d2)
    b = d0 * d1 * a
    frame[0, 0] = 1.0 + sign * d0 * d0 * a
    frame[0, 1] = sign * b
    frame[0, 2] = -sign * d0
    frame[1, 0] = b
    frame[1, 1] = sign + d1 * d1 * a
    frame[1, 2] = -d1
    frame[2, 0] = d0
    frame[2, 1] = d1
    frame[2, 2] = d2


@njit(**CALL)
def align_frame(cps, k, frame):
    """Turn a ray frame's e1, e2 about the ray to fit patch ``k``'s projection.

    In the ray's frame the chip's boxes are rectangles around the projected control
    points, so their axes decide how loosely the rectangles fit: a patch seen at a slant
    projects to a skewed parallelogram, whose rectangles in a badly turned frame overlap
    their neighbours' and return many results per crossing.  Of the two frames with e1
    along a projected side of the patch's corner parallelogram (the sides u and v, from
    the corner differences), the one whose rectangle around that parallelogram is
    smaller is taken; for a degenerate projection the frame stays as it is.

    Parameters
    ----------
    cps : (P, 4, 4, 3) float
    frame : (3, 3) float
        Rows e1, e2, d; e1 and e2 are replaced (still right-handed, orthonormal).
    """
    # Projected sides of the corner parallelogram, in (e1, e2)
    ux = 0.0
    uy = 0.0
    vx = 0.0
    vy = 0.0
    for c in range(3):
        du = (cps[k, 3, 0, c] - cps[k, 0, 0, c]) + (cps[k, 3, 3, c] - cps[k, 0, 3, c])
        dv = (cps[k, 0, 3, c] - cps[k, 0, 0, c]) + (cps[k, 3, 3, c] - cps[k, 3, 0, c])
        ux += frame[0, c] * du
        uy += frame[1, c] * du
        vx += frame[0, c] * dv
        vy += frame[1, c] * dv
    lu = math.sqrt(ux * ux + uy * uy)
    lv = math.sqrt(vx * vx + vy * vy)
    cross = abs(ux * vy - uy * vx)
    if not (lu > 0.0 and lv > 0.0 and cross > 0.0):
        return
    # Rectangle areas with e1 along u, and along v
    area_u = (lu + abs(ux * vx + uy * vy) / lu) * cross / lu
    area_v = (lv + abs(ux * vx + uy * vy) / lv) * cross / lv
    if area_u <= area_v:
        c0 = ux / lu
        s0 = uy / lu
    else:
        c0 = vx / lv
        s0 = vy / lv
    for c in range(3):
        e1 = c0 * frame[0, c] + s0 * frame[1, c]
        e2 = c0 * frame[1, c] - s0 * frame[0, c]
        frame[0, c] = e1
        frame[1, c] = e2


@njit(**CALL)
def prescale(cps, k, frame, bits, guard, q, p, m):
    """Move a patch into the chip's frame and quantize it to L-bit fixed point.

    The patch is moved about its own first control point ``c0 = cps[k, 0, 0]``, not about
    a ray's origin, so the chip's control points depend on the patch and the frame alone:
    rays that share a direction share them (:func:`_lanes.search_pairs` prescales such a
    patch once).  Arrays are passed whole with an index rather than as rows: a row view
    costs a pair of reference-count updates, which in the hot loops costs more than the
    arithmetic.

    Parameters
    ----------
    cps : (P, 4, 4, 3) float
        World control points ``[patch, i_u, j_v, xyz]``; patch ``k`` is prescaled.
    frame : (3, 3) float
        Rows are the chip's axes in world coordinates (identity for the world frame).
    bits, guard : int
        L and G; the grid unit is ``2**-(L+G)`` of the power-of-two scaled box.
    q : (3, 4, 4) int64
        Output: ``floor((p - m) s 2**L) * 2**G`` with p the control points in the frame
        (about c0), m their minimum corner, s the power of two putting the largest extent
        in [1/2, 1).
    p : (4, 4, 3) float
        Output: the control points in the frame (float64, before the shift).
    m : (3,) float
        Output: the minimum corner.

    Returns
    -------
    unit : float
        Grid units per world length unit, ``s 2**(L+G)``.
    far : float
        ``max ||cp - c0||_1`` over the control points (the scale of the rounding bound,
        :func:`ray_in_chip`).
    """
    # (Running minima and maxima in locals: the arrays may alias, which would keep LLVM
    # from holding them in registers.)
    m0 = m1 = m2 = np.inf
    x0 = x1 = x2 = -np.inf
    far = 0.0
    o0 = cps[k, 0, 0, 0]
    o1 = cps[k, 0, 0, 1]
    o2 = cps[k, 0, 0, 2]
    f00, f01, f02 = frame[0, 0], frame[0, 1], frame[0, 2]
    f10, f11, f12 = frame[1, 0], frame[1, 1], frame[1, 2]
    f20, f21, f22 = frame[2, 0], frame[2, 1], frame[2, 2]
    # Change of frame, in float64
    for i in range(4):
        for j in range(4):
            r0 = cps[k, i, j, 0] - o0
            r1 = cps[k, i, j, 1] - o1
            r2 = cps[k, i, j, 2] - o2
            n1 = abs(r0) + abs(r1) + abs(r2)
            if n1 > far:
                far = n1
            v0 = f00 * r0 + f01 * r1 + f02 * r2
            v1 = f10 * r0 + f11 * r1 + f12 * r2
            v2 = f20 * r0 + f21 * r1 + f22 * r2
            p[i, j, 0] = v0
            p[i, j, 1] = v1
            p[i, j, 2] = v2
            if v0 < m0:
                m0 = v0
            if v0 > x0:
                x0 = v0
            if v1 < m1:
                m1 = v1
            if v1 > x1:
                x1 = v1
            if v2 < m2:
                m2 = v2
            if v2 > x2:
                x2 = v2
    m[0] = m0
    m[1] = m1
    m[2] = m2
    ext = 0.0
    for e in (x0 - m0, x1 - m1, x2 - m2):
        if e > ext:
            ext = e
    # Choose the power-of-two scale: largest extent into [1/2, 1)
    if ext == 0.0:
        ext = max(abs(o0) + abs(o1) + abs(o2), 1.0)
    expo = math.frexp(ext)[1]
    scale_l = math.ldexp(1.0, bits - expo)  # s 2**L
    one_g = np.int64(1) << guard
    # Quantize: floor, so the chip's value never exceeds the true one
    for i in range(4):
        for j in range(4):
            q[0, i, j] = np.int64(np.floor((p[i, j, 0] - m0) * scale_l)) * one_g
            q[1, i, j] = np.int64(np.floor((p[i, j, 1] - m1) * scale_l)) * one_g
            q[2, i, j] = np.int64(np.floor((p[i, j, 2] - m2) * scale_l)) * one_g
    unit = math.ldexp(scale_l, guard)
    return unit, far


@njit(**INLINE)
def split_grid(q, g, h):
    """Split a bicubic patch at u = v = 1/2 by adding and halving (de Casteljau).

    Parameters
    ----------
    q : (3, 4, 4) int64
    g : (3, 7, 7) int64
        Output grid; quadrant (a, b) is ``g[:, 3a:3a+4, 3b:3b+4]``.
    h : (7, 4) int64
        Scratch.

    Notes
    -----
    Every ``>> 1`` truncates: a result is the exact average of its (already rounded)
    inputs minus 0 or 1/2 grid unit.  The three levels of one curve split therefore lose
    at most 1/2, 1 and 3/2 units, always downwards; see the package docstring.
    """
    for c in range(3):
        # Split along u: each column j of 4 points becomes 7
        for j in range(4):
            a = q[c, 0, j]
            b = q[c, 1, j]
            cc = q[c, 2, j]
            d = q[c, 3, j]
            ab = (a + b) >> 1
            bc = (b + cc) >> 1
            cd = (cc + d) >> 1
            abc = (ab + bc) >> 1
            bcd = (bc + cd) >> 1
            h[0, j] = a
            h[1, j] = ab
            h[2, j] = abc
            h[3, j] = (abc + bcd) >> 1
            h[4, j] = bcd
            h[5, j] = cd
            h[6, j] = d
        # Split along v: each of the 7 rows of 4 points becomes 7
        for i in range(7):
            a = h[i, 0]
            b = h[i, 1]
            cc = h[i, 2]
            d = h[i, 3]
            ab = (a + b) >> 1
            bc = (b + cc) >> 1
            cd = (cc + d) >> 1
            abc = (ab + bc) >> 1
            bcd = (bc + cd) >> 1
            g[c, i, 0] = a
            g[c, i, 1] = ab
            g[c, i, 2] = abc
            g[c, i, 3] = (abc + bcd) >> 1
            g[c, i, 4] = bcd
            g[c, i, 5] = cd
            g[c, i, 6] = d


@njit(**INLINE)
def quadrant_tests(g, pad_lo, pad_hi, stack_b, sp, o, d, inv, widen, boxes, tt):
    """Slab tests of the ray against the padded boxes of the four quadrants of a split grid.

    Axis by axis, each quadrant's extent is built only while the ray is still inside its
    box along the axes done so far; the axes with a zero direction component go first
    (in the ray's own frame those are the two across the ray: exact interval checks that
    reject most quadrants before the third axis is looked at).  Each padded extent is
    clipped to the parent's box: the exact subpatch lies in both, so clipping keeps every
    true intersection and makes boxes nest (a child never pokes out of its parent).

    Parameters
    ----------
    g : (3, 7, 7) int64
    pad_lo, pad_hi : float
        Grid units subtracted from the minima and added to the maxima.
    stack_b : (S, 3, 3) float
        The stack's boxes; ``stack_b[sp, 0]`` and ``stack_b[sp, 1]`` are the parent's box.
    o, d, inv : (3,) float
        Ray origin, direction, and ``1/d`` (0 where d is 0).
    widen : float
        Relative widening of each slab's t-interval (see :func:`slab`).
    boxes : (4, 2, 3) float
        Output: the box of quadrant (a, b) is ``boxes[2 a + b]`` (complete on a hit).
    tt : (4, 2) float
        Output: (t_in, t_out) per quadrant; t_in > t_out is a miss.
    """
    for k in range(4):
        tt[k, 0] = 0.0
        tt[k, 1] = np.inf
    for p in range(2):
        for c in range(3):
            # Pass 0: axes across the ray; pass 1: the others
            if (p == 0) != (d[c] == 0.0):
                continue
            plo = stack_b[sp, 0, c]
            phi = stack_b[sp, 1, c]
            for k in range(4):
                if tt[k, 0] > tt[k, 1]:
                    continue
                i0 = 3 * (k // 2)
                j0 = 3 * (k % 2)
                lo = g[c, i0, j0]
                hi = lo
                for i in range(i0, i0 + 4):
                    for j in range(j0, j0 + 4):
                        v = g[c, i, j]
                        lo = min(lo, v)
                        hi = max(hi, v)
                flo = max(float(lo) - pad_lo, plo)
                fhi = min(float(hi) + pad_hi, phi)
                boxes[k, 0, c] = flo
                boxes[k, 1, c] = fhi
                if p == 0:
                    if o[c] < flo or o[c] > fhi:
                        tt[k, 0] = 1.0
                        tt[k, 1] = 0.0
                else:
                    ta = (flo - o[c]) * inv[c]
                    tb = (fhi - o[c]) * inv[c]
                    lo_t = min(ta, tb)
                    hi_t = max(ta, tb)
                    lo_t -= abs(lo_t) * widen
                    hi_t += abs(hi_t) * widen
                    tt[k, 0] = max(tt[k, 0], lo_t)
                    tt[k, 1] = min(tt[k, 1], hi_t)


@njit(**INLINE)
def slab_scalars(l0, l1, l2, h0, h1, h2, o0, o1, o2, d0, d1, d2, i0, i1, i2, widen):
    """:func:`slab` on scalars: the box ``(l, h)``, origin ``o``, direction ``d`` and
    ``i = 1/d`` (0 where d is 0).  No arrays, so inlined it has nothing to
    reference-count (the culling's per-node test)."""
    t0 = 0.0
    t1 = np.inf
    for c in range(3):
        o = o0 if c == 0 else (o1 if c == 1 else o2)
        dc = d0 if c == 0 else (d1 if c == 1 else d2)
        iv = i0 if c == 0 else (i1 if c == 1 else i2)
        lo = l0 if c == 0 else (l1 if c == 1 else l2)
        hi = h0 if c == 0 else (h1 if c == 1 else h2)
        if dc == 0.0:
            # an exact interval check on the origin: its slab spans all t
            if o < lo or o > hi:
                return 1.0, 0.0
            continue
        ta = (lo - o) * iv
        tb = (hi - o) * iv
        lo_t = min(ta, tb)
        hi_t = max(ta, tb)
        lo_t -= abs(lo_t) * widen
        hi_t += abs(hi_t) * widen
        t0 = max(t0, lo_t)
        t1 = min(t1, hi_t)
    return t0, t1


@njit(**CALL)
def slab(box, o, d, inv, widen):
    """Ray/box slab test on the half-line ``o + t d``, t >= 0.

    Parameters
    ----------
    box : (2, 3) float
    o, d, inv : (3,) float
        Origin, direction and componentwise ``1/d`` (0 where d is 0).
    widen : float
        Relative widening of each slab's t-interval, ``2 gamma_3`` (pbrt-v4): the
        computed interval then contains the exact one.

    Returns
    -------
    t_in, t_out : float
        t_in > t_out means a miss.  A zero direction component is tested as an exact
        interval check on the origin (its slab then spans all t): no 0 * inf NaN can occur.
    """
    return slab_scalars(box[0, 0], box[0, 1], box[0, 2], box[1, 0], box[1, 1], box[1, 2],
                        o[0], o[1], o[2], d[0], d[1], d[2], inv[0], inv[1], inv[2], widen)


@njit(**INLINE)
def corner_cross(x00, y00, z00, x03, y03, z03, x30, y30, z30, x33, y33, z33):
    """Unnormalized normal from a subpatch's four corner control points (grid units).

    The corners lie on the patch.  The diagonals' cross product ``(P33 - P00) x (P03 - P30)``
    is twice ``dS/du x dS/dv`` for a planar parallelogram and stays non-zero when one edge
    collapses (a sphere pole); when both diagonals are parallel the sums of opposite edges
    are used.  Returns (n0, n1, n2) in the chip frame.
    """
    a0 = float(x33 - x00)
    a1 = float(y33 - y00)
    a2 = float(z33 - z00)
    b0 = float(x03 - x30)
    b1 = float(y03 - y30)
    b2 = float(z03 - z30)
    n0 = a1 * b2 - a2 * b1
    n1 = a2 * b0 - a0 * b2
    n2 = a0 * b1 - a1 * b0
    if n0 == 0.0 and n1 == 0.0 and n2 == 0.0:
        # Both diagonals parallel: fall back to the sums of opposite edges
        a0 = float(x30 - x00 + x33 - x03)
        a1 = float(y30 - y00 + y33 - y03)
        a2 = float(z30 - z00 + z33 - z03)
        b0 = float(x03 - x00 + x33 - x30)
        b1 = float(y03 - y00 + y33 - y30)
        b2 = float(z03 - z00 + z33 - z30)
        n0 = a1 * b2 - a2 * b1
        n1 = a2 * b0 - a0 * b2
        n2 = a0 * b1 - a1 * b0
    return n0, n1, n2


@njit(**CALL)
def world_unit(n0, n1, n2, e1x, e1y, e1z, e2x, e2y, e2z, e3x, e3y, e3z, out):
    """Rotate a chip-frame vector back to world axes (the frame's rows are e1, e2, e3)
    and normalize it into ``out (3,)``; a zero vector stays zero."""
    out[0] = e1x * n0 + e2x * n1 + e3x * n2
    out[1] = e1y * n0 + e2y * n1 + e3y * n2
    out[2] = e1z * n0 + e2z * n1 + e3z * n2
    nn = np.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    if nn > 0.0:
        for k in range(3):
            out[k] /= nn


@njit(**CALL)
def corner_normal(g, a, b, frame, out):
    """Normal of quadrant (a, b) of a split grid from its corners (paper, Extensions):
    :func:`corner_cross`, rotated back to world axes and normalized (:func:`world_unit`)."""
    i0 = 3 * a
    j0 = 3 * b
    n0, n1, n2 = corner_cross(
        g[0, i0, j0], g[1, i0, j0], g[2, i0, j0],
        g[0, i0, j0 + 3], g[1, i0, j0 + 3], g[2, i0, j0 + 3],
        g[0, i0 + 3, j0], g[1, i0 + 3, j0], g[2, i0 + 3, j0],
        g[0, i0 + 3, j0 + 3], g[1, i0 + 3, j0 + 3], g[2, i0 + 3, j0 + 3])
    world_unit(n0, n1, n2, frame[0, 0], frame[0, 1], frame[0, 2], frame[1, 0], frame[1, 1],
               frame[1, 2], frame[2, 0], frame[2, 1], frame[2, 2], out)


@njit(**INLINE)
def slab_widen():
    """Relative widening of a slab's t-interval, ``2 gamma_3`` (see :func:`slab`)."""
    u = 2.0 ** -53
    return 2.0 * (3.0 * u / (1.0 - 3.0 * u))


@njit(**CALL)
def inverse_direction(d, inv):
    """``inv = 1 / d`` componentwise, 0 where d is 0 (the slab tests' convention)."""
    for c in range(3):
        inv[c] = 1.0 / d[c] if d[c] != 0.0 else 0.0


@njit(**JIT)
def pad_table(max_depth, guard, stage_length, stages, pre, pad_hi, store):
    """Upward box padding per depth, in grid units: the rounding model's bound.

    ``pad_hi[d] = pre + 2**G + E_d`` where ``2**G`` covers the floor in quantization and
    ``E_d = 3 d + (stores before d) (2**G - 1)`` the truncations of d quadrant splits and
    of the stage stores.  The downward padding is ``pre`` alone, since every rounding
    in the datapath rounds down.

    Parameters
    ----------
    pad_hi : (max_depth + 1,) float
        Output.
    store : (max_depth + 1,) bool
        Output: depths at which a subpatch's control points are stored back to L bits.
    """
    store[:] = False
    # Stage k (k = 1 .. N-1) starts from control points stored at depth k (Ds - 1): the
    # chain of Ds subdivide-and-select stages regenerates every level up to the next store
    step = stage_length - 1
    for k in range(1, stages):
        if 0 < k * step < max_depth:
            store[k * step] = True
    e = 0.0
    one_g = float(np.int64(1) << guard)
    for dd in range(max_depth + 1):
        if dd > 0:
            e += 3.0
        if store[dd]:
            e += one_g - 1.0
        pad_hi[dd] = pre + one_g + e


@njit(**JIT)
def workspace(max_depth):
    """Scratch arrays for :func:`intersect_pair`, allocated once per thread.

    Returns a tuple: the stack (control points (S, 3, 4, 4) int64, (depth, iu, iv) (S, 3)
    int64, box and t (S, 3, 3) float) with S = 3 D + 2, the split grid (3, 7, 7) and its
    scratch (7, 4), the prescaled patch (3, 4, 4) and its float copy (4, 4, 3), the
    per-depth padding (D + 1,) and stage stores (D + 1,), and small float scratch.
    """
    s = 3 * max_depth + 2
    return (np.empty((s, 3, 4, 4), np.int64), np.empty((s, 3), np.int64), np.empty((s, 3, 3)),
            np.empty((3, 7, 7), np.int64), np.empty((7, 4), np.int64),
            np.empty((3, 4, 4), np.int64), np.empty((4, 4, 3)),
            np.empty(max_depth + 1), np.zeros(max_depth + 1, np.bool_),
            np.empty((12, 3)), np.empty((4, 2, 3)), np.empty((4, 3)), np.empty(4, np.int64),
            np.empty((3, 3)))


@njit(**JIT)
def search(q, o, d, unit, pre, max_depth, guard, stage_length, stages, acc_grid, nearest,
           frame, ws, res_i, res_f, max_nodes):
    """Depth-first subdivision search of one ray against one prescaled patch.

    Parameters
    ----------
    q : (3, 4, 4) int64
        Prescaled, quantized control points.
    o, d : (3,) float
        Ray origin (grid units, in the chip frame, *not yet moved*) and unit direction.
    unit, pre : float
        Grid units per world unit, and the frame-change error bound (grid units).
    max_depth, guard, stage_length, stages : int
    acc_grid : float
        A hit box smaller than this (grid units) along every axis is a result; so is one
        whose control points span under one L-bit step (``2**G``) along every axis.
    nearest : bool
        Nearest mode: prune boxes entered beyond the nearest result's box, near-first.
    frame : (3, 3) float
        Chip axes in world coordinates, to rotate normals back.
    ws : tuple
        :func:`workspace` of at least this depth.
    res_i : (K, 3) int64, res_f : (K, 5) float
        Output rows (iu, iv, depth) and (t_in, t_out, nx, ny, nz); t in world units from the
        original origin.  K >= 1.
    max_nodes : int
        The search stops once it has tested more boxes than this.

    Returns
    -------
    n_results : int
        Results found.  K + 1 means the search stopped, for lack of room (all mode) or
        past ``max_nodes``.
    nodes : int
        Boxes tested (the root included).
    subdivisions : int
        Quadrant splits performed.
    """
    (stack_q, stack_m, stack_b, g, h, _q, _p, pad_hi, store, fs, kid_box, kid_t, kids_o,
     _frame) = ws
    inv = fs[0]
    om = fs[1]
    nrm = fs[2]
    root = fs[5:7]
    kids_t = fs[7]
    inverse_direction(d, inv)
    u = 2.0 ** -53
    widen = slab_widen()
    pad_table(max_depth, guard, stage_length, stages, pre, pad_hi, store)
    pad_lo = pre
    step = float(np.int64(1) << guard)
    cap = res_i.shape[0]
    nodes = 1
    subdivisions = 0
    n_res = 0
    best_in = np.inf
    best_out = np.inf

    # Root box and the ray's entry point on it; the origin moves there
    t_in, t_out, move_pad = root_entry(q, o, d, inv, pad_lo, pad_hi[0], widen, root, om)
    if t_in > t_out:
        return 0, nodes, subdivisions
    t_entry = t_in
    if move_pad > 0.0:
        # Its rounding is padded into every box below
        pad_lo += move_pad
        for dd in range(max_depth + 1):
            pad_hi[dd] += move_pad

    # Push the root
    for c in range(3):
        for i in range(4):
            for j in range(4):
                stack_q[0, c, i, j] = q[c, i, j]
        stack_b[0, 0, c] = root[0, c]
        stack_b[0, 1, c] = root[1, c]
    stack_m[0, 0] = 0
    stack_m[0, 1] = 0
    stack_m[0, 2] = 0
    stack_b[0, 2, 0] = 0.0
    stack_b[0, 2, 1] = t_out - t_entry
    sp = 1
    while sp > 0:
        if nodes > max_nodes:
            # Past the budget: the host searches it again shallower
            return cap + 1, nodes, subdivisions
        sp -= 1
        depth = stack_m[sp, 0]
        iu = stack_m[sp, 1]
        iv = stack_m[sp, 2]
        if nearest and stack_b[sp, 2, 0] > best_out:
            continue
        # Subdivide into quadrants
        split_grid(stack_q[sp], g, h)
        subdivisions += 1
        cd = depth + 1
        nk = 0
        quadrant_tests(g, pad_lo, pad_hi[cd], stack_b, sp, om, d, inv, widen, kid_box, kid_t)
        for a in range(2):
            for b in range(2):
                nodes += 1
                k = 2 * a + b
                box = kid_box[k]
                ti = kid_t[k, 0]
                to = kid_t[k, 1]
                if ti > to:
                    continue
                if nearest and ti > best_out:
                    continue
                # Termination: depth D reached, the box within the accuracy, or the
                # control points within one L-bit step (the padded box under the step plus
                # the padding; exact integers): the chip cannot tell their parts apart
                thr = max(acc_grid, (step + pad_lo) + pad_hi[cd])
                small = True
                for c in range(3):
                    if box[1, c] - box[0, c] >= thr:
                        small = False
                if cd >= max_depth or small:
                    # World t, rounded outwards (the sum is the one rounding)
                    sa = t_entry + ti
                    sb = t_entry + to
                    tin_w = (sa - abs(sa) * 2.0 * u) / unit
                    tout_w = (sb + abs(sb) * 2.0 * u) / unit
                    slot = n_res
                    if nearest:
                        if tin_w >= best_in:
                            continue
                        best_in = tin_w
                        best_out = to
                        slot = 0
                        n_res = 1
                    else:
                        n_res += 1
                        if slot >= cap:
                            # Out of room: stop; the host retries with more room or less depth
                            return n_res, nodes, subdivisions
                    corner_normal(g, a, b, frame, nrm)
                    res_i[slot, 0] = 2 * iu + a
                    res_i[slot, 1] = 2 * iv + b
                    res_i[slot, 2] = cd
                    res_f[slot, 0] = tin_w
                    res_f[slot, 1] = tout_w
                    res_f[slot, 2] = nrm[0]
                    res_f[slot, 3] = nrm[1]
                    res_f[slot, 4] = nrm[2]
                    continue
                # Needs further testing: keep it for the stack
                kids_o[nk] = k
                kids_t[nk] = ti
                nk += 1
        if nk == 0:
            continue
        # Nearest mode pushes far-first so the nearest child is popped first
        if nearest:
            for x in range(1, nk):
                y = x
                while y > 0 and kids_t[y - 1] < kids_t[y]:
                    kids_t[y - 1], kids_t[y] = kids_t[y], kids_t[y - 1]
                    kids_o[y - 1], kids_o[y] = kids_o[y], kids_o[y - 1]
                    y -= 1
        trunc = store[cd]
        for x in range(nk):
            k = kids_o[x]
            a = k // 2
            b = k % 2
            i0 = 3 * a
            j0 = 3 * b
            for c in range(3):
                for i in range(4):
                    for j in range(4):
                        v = g[c, i0 + i, j0 + j]
                        if trunc:
                            # A stage boundary: the chip stores these control points in L bits
                            v = (v >> guard) << guard
                        stack_q[sp, c, i, j] = v
            stack_m[sp, 0] = cd
            stack_m[sp, 1] = 2 * iu + a
            stack_m[sp, 2] = 2 * iv + b
            for c in range(3):
                stack_b[sp, 0, c] = kid_box[k, 0, c]
                stack_b[sp, 1, c] = kid_box[k, 1, c]
            stack_b[sp, 2, 0] = kid_t[k, 0]
            stack_b[sp, 2, 1] = kid_t[k, 1]
            sp += 1
    return n_res, nodes, subdivisions


@njit(**JIT)
def grown(rows, n, cap):
    """A copy of ``rows`` ((N, k) array) with room for ``cap`` rows; its first n kept."""
    out = np.empty((cap, rows.shape[1]), rows.dtype)
    out[:n] = rows[:n]
    return out


@njit(**CALL)
def root_entry(q, o, d, inv, pad_lo, pad_hi0, widen, root, om):
    """The root's padded box, the ray's slab test against it, and the origin moved there.

    Parameters
    ----------
    q : (3, 4, 4) int64
        Prescaled control points.
    o, d, inv : (3,) float
        Ray origin (grid units), direction and ``1/d`` (0 where d is 0), chip frame.
    pad_lo, pad_hi0 : float
        The rounding model's downward and depth-0 upward padding (grid units).
    widen : float
        As :func:`slab`.
    root : (2, 3) float
        Output: the padded root box, grown by the origin move's own rounding on a hit.
    om : (3,) float
        Output on a hit: the origin moved to the entry point ``o + t_in d``.

    Returns
    -------
    t_in, t_out : float
        The slab interval (t_in > t_out: a miss, and the outputs are incomplete).
    move_pad : float
        Bound on the move's rounding, ``2 u (|o| + t |d|)`` per coordinate with a non-zero
        direction component, rounded up (in the ray frame only the third coordinate moves).
    """
    for c in range(3):
        lo = q[c, 0, 0]
        hi = lo
        for i in range(4):
            for j in range(4):
                v = q[c, i, j]
                lo = min(lo, v)
                hi = max(hi, v)
        root[0, c] = float(lo)
        root[1, c] = float(hi)
    return root_entry_box(o, d, inv, pad_lo, pad_hi0, widen, root, om)


@njit(**CALL)
def root_entry_box(o, d, inv, pad_lo, pad_hi0, widen, root, om):
    """:func:`root_entry` from the control points' extent already in ``root`` (as floats,
    rows lo and hi): padded there, then the same."""
    u = 2.0 ** -53
    for c in range(3):
        root[0, c] = root[0, c] - pad_lo
        root[1, c] = root[1, c] + pad_hi0
    t_in, t_out = slab(root, o, d, inv, widen)
    if t_in > t_out:
        return t_in, t_out, 0.0
    move_err = 0.0
    for c in range(3):
        om[c] = o[c] + t_in * d[c]
        if d[c] != 0.0:
            move_err = max(move_err, 2.0 * u * (abs(o[c]) + abs(t_in * d[c])))
    move_pad = np.ceil(move_err)
    if move_pad > 0.0:
        for c in range(3):
            root[0, c] -= move_pad
            root[1, c] += move_pad
    return t_in, t_out, move_pad


@njit(**CALL)
def patch_in_chip(cps, k, dirs, r, world_frame, bits, guard, q, p, m, frame):
    """Choose the chip's frame for patch ``k`` and ray direction ``dirs[r]``, and prescale
    the patch in it (:func:`prescale`).  What it computes depends on the patch and the
    direction only, not on the ray's origin.

    Parameters
    ----------
    cps : (P, 4, 4, 3) float
    dirs : (R, 3) float
        Unit directions; ``dirs[r]`` is used.
    world_frame : bool
        Prescale in world axes (True) or in the ray's own frame (False).
    q, p, m : as :func:`prescale`
    frame : (3, 3) float
        Output: the chip's axes in world coordinates.

    Returns
    -------
    unit, far : float
        As :func:`prescale`.
    skew : float
        Bound on how far the ray leaves the frame's third axis per unit length (the ray
        frame's ``|e1 . d|, |e2 . d|`` as computed, plus their rounding; 0 in the world
        frame, where the ray is not an axis).
    """
    if world_frame:
        for a in range(3):
            for b in range(3):
                frame[a, b] = 1.0 if a == b else 0.0
        skew = 0.0
    else:
        ray_frame(dirs, r, frame)
        align_frame(cps, k, frame)
        # How far the computed e1, e2 are from orthogonal to the ray: the products as
        # computed, plus their own rounding (gamma_3 |e| |d|, under 4 u for unit rows)
        s1 = abs(frame[0, 0] * dirs[r, 0] + frame[0, 1] * dirs[r, 1]
                 + frame[0, 2] * dirs[r, 2])
        s2 = abs(frame[1, 0] * dirs[r, 0] + frame[1, 1] * dirs[r, 1]
                 + frame[1, 2] * dirs[r, 2])
        skew = max(s1, s2) + 4.0 * 2.0 ** -53
    unit, far = prescale(cps, k, frame, bits, guard, q, p, m)
    return unit, far, skew


@njit(**CALL)
def ray_in_chip(cps, k, origins, dirs, r, world_frame, accuracy, m, unit, far, skew, frame, o,
                d):
    """Put ray ``r`` in the chip frame of a patch prescaled by :func:`patch_in_chip`.

    Parameters
    ----------
    cps : (P, 4, 4, 3) float
    origins, dirs : (R, 3) float
        World rays, unit directions; ray ``r`` is used.
    m, unit, far, skew, frame
        The patch's prescale (:func:`patch_in_chip`).
    o, d : (3,) float
        Output: the ray origin (grid units, about the patch's minimum corner m) and unit
        direction in the chip frame.

    Returns
    -------
    pre : float
        Bound, in grid units, on the floating-point error of the frame change between
        the ray and the patch's control points.
    acc_grid : float
        The accuracy in grid units (0 for none).  Whatever it is, :func:`search` takes a
        subpatch whose control points span under one L-bit step as a result.

    Notes
    -----
    Rounding (``c0`` the patch's first control point, ``far = max ||cp - c0||_1``,
    ``n1 = ||o - c0||_1``): a control point in the frame, ``F (cp - c0)``, is off by at most
    ``gamma_4 far`` (one subtraction, a three-term dot product), and its shift by m by
    ``u |v - m| <= 2 u far``; the ray's origin likewise by ``gamma_4 n1 + u (n1 + far)``.
    Only the difference between the two matters (m is a common shift, its own error
    cancels), so ``gamma_6 (2 far + n1)`` bounds it.  In the ray frame the chip takes the
    ray as exactly the third axis, while the computed axes are orthogonal to it only to
    within ``skew``: over its length to the patch, at most ``far + n1``, the ray strays
    from that axis by at most ``skew (far + n1)``.
    """
    c0 = cps[k, 0, 0, 0]
    c1 = cps[k, 0, 0, 1]
    c2 = cps[k, 0, 0, 2]
    r0 = origins[r, 0] - c0
    r1 = origins[r, 1] - c1
    r2 = origins[r, 2] - c2
    n1 = abs(r0) + abs(r1) + abs(r2)
    w0 = dirs[r, 0]
    w1 = dirs[r, 1]
    w2 = dirs[r, 2]
    for c in range(3):
        # The ray's origin in grid units (the scaling by the power of two is exact)
        o[c] = ((frame[c, 0] * r0 + frame[c, 1] * r1 + frame[c, 2] * r2) - m[c]) * unit
        d[c] = frame[c, 0] * w0 + frame[c, 1] * w1 + frame[c, 2] * w2
    if not world_frame:
        d[0] = 0.0
        d[1] = 0.0
        d[2] = 1.0
    u = 2.0 ** -53
    g6 = 6.0 * u / (1.0 - 6.0 * u)
    pre = np.ceil((g6 * (2.0 * far + n1) + skew * (far + n1)) * unit) + 1.0
    return pre, accuracy * unit


@njit(**CALL)
def chip_ray(cps, k, origins, dirs, r, world_frame, bits, guard, accuracy, q, p, m, o, d,
             frame):
    """Choose the chip's frame for one pair, prescale the patch and put the ray in it
    (:func:`patch_in_chip`, then :func:`ray_in_chip`).

    Parameters
    ----------
    cps : (P, 4, 4, 3) float
        Patch ``k`` is prescaled.
    origins, dirs : (R, 3) float
        World rays, unit directions; ray ``r`` is used.
    world_frame : bool
        Prescale in world axes (True) or in the ray's own frame (False).
    accuracy : float
        World-unit accuracy requirement, 0 for none.
    q, p, m : as :func:`prescale`
    o, d : (3,) float
        Output: the ray origin and unit direction in the chip frame (origin in grid units).
    frame : (3, 3) float
        Output: the chip's axes in world coordinates.

    Returns
    -------
    unit : float
        As :func:`prescale`.
    pre, acc_grid : float
        As :func:`ray_in_chip`.
    """
    unit, far, skew = patch_in_chip(cps, k, dirs, r, world_frame, bits, guard, q, p, m, frame)
    pre, acc_grid = ray_in_chip(cps, k, origins, dirs, r, world_frame, accuracy, m, unit, far,
                                skew, frame, o, d)
    return unit, pre, acc_grid


@njit(**JIT)
def intersect_pair(cp, origin, direction, world_frame, bits, guard, max_depth, stage_length,
                   stages, accuracy, nearest, ws, res_i, res_f, max_nodes):
    """Host side of one ray/patch pair: choose the frame, prescale, run the search.

    Parameters
    ----------
    cp : (4, 4, 3) float
    origin, direction : (3,) float
        World ray; ``direction`` is unit length.
    world_frame : bool
        Prescale in world axes (True) or in the ray's own frame (False).
    accuracy : float
        World-unit accuracy requirement, 0 for none.
    ws : tuple
        :func:`workspace`.
    max_nodes : int
        As :func:`search`.

    Returns
    -------
    n_results, nodes, subdivisions : int
        As :func:`search`.
    """
    q = ws[5]
    fs = ws[9]
    frame = ws[13]
    unit, pre, acc_grid = chip_ray(cp.reshape((1, 4, 4, 3)), 0, origin.reshape((1, 3)),
                                   direction.reshape((1, 3)), 0, world_frame, bits, guard,
                                   accuracy, q, ws[6], fs[8], fs[10], fs[11], frame)
    return search(q, fs[10], fs[11], unit, pre, max_depth, guard, stage_length, stages,
                  acc_grid, nearest, frame, ws, res_i, res_f, max_nodes)
