"""A plain float64 version of the chip's search, for bench/kernel.py to compare against.

One ray, one patch, depth-first to a fixed depth D: the axis-aligned box of the control
points (world axes), a slab test, an explicit stack of control points, de Casteljau at 1/2
in float64.  No prescaling, no padding, no frame change, no tricks.  Deliberately the
obvious code: it is the yardstick, not a second kernel.
"""
from __future__ import annotations

import numpy as np
from numba import njit

JIT = dict(cache=True, nogil=True)


@njit(**JIT)
def _slab(lo, hi, o, inv, d):
    t0 = 0.0
    t1 = np.inf
    for c in range(3):
        if d[c] == 0.0:
            if o[c] < lo[c] or o[c] > hi[c]:
                return 1.0, 0.0
            continue
        ta = (lo[c] - o[c]) * inv[c]
        tb = (hi[c] - o[c]) * inv[c]
        t0 = max(t0, min(ta, tb))
        t1 = min(t1, max(ta, tb))
    return t0, t1


@njit(**JIT)
def baseline_workspace(max_depth):
    s = 3 * max_depth + 2
    return (np.empty((s, 4, 4, 3)), np.empty((s, 3), np.int64), np.empty((7, 7, 3)),
            np.empty((7, 4, 3)), np.empty(3), np.empty(3), np.empty(3))


@njit(**JIT)
def baseline_pair(cp, o, d, max_depth, ws):
    """Search ray ``o + t d`` (t >= 0) against patch ``cp`` (4, 4, 3) to depth ``max_depth``.

    Returns (results, nodes, subdivisions, t_sum, u_sum, v_sum): counts of boxes tested and
    splits, and the sums of the result centres' t (box entry/exit midpoint), u, v.
    """
    stack, stack_m, g, h, lo, hi, inv = ws
    for c in range(3):
        inv[c] = 1.0 / d[c] if d[c] != 0.0 else 0.0
    nodes = 1
    subs = 0
    nres = 0
    tsum = 0.0
    usum = 0.0
    vsum = 0.0
    for c in range(3):
        lo[c] = np.inf
        hi[c] = -np.inf
    for i in range(4):
        for j in range(4):
            for c in range(3):
                lo[c] = min(lo[c], cp[i, j, c])
                hi[c] = max(hi[c], cp[i, j, c])
    t0, t1 = _slab(lo, hi, o, inv, d)
    if t0 > t1:
        return 0, nodes, subs, 0.0, 0.0, 0.0
    stack[0] = cp
    stack_m[0, 0] = 0
    stack_m[0, 1] = 0
    stack_m[0, 2] = 0
    sp = 1
    while sp > 0:
        sp -= 1
        depth = stack_m[sp, 0]
        iu = stack_m[sp, 1]
        iv = stack_m[sp, 2]
        p = stack[sp]
        subs += 1
        # split in u (columns), then in v (rows)
        for j in range(4):
            for c in range(3):
                a = p[0, j, c]
                b = p[1, j, c]
                cc = p[2, j, c]
                dd = p[3, j, c]
                ab = 0.5 * (a + b)
                bc = 0.5 * (b + cc)
                cd = 0.5 * (cc + dd)
                abc = 0.5 * (ab + bc)
                bcd = 0.5 * (bc + cd)
                h[0, j, c] = a
                h[1, j, c] = ab
                h[2, j, c] = abc
                h[3, j, c] = 0.5 * (abc + bcd)
                h[4, j, c] = bcd
                h[5, j, c] = cd
                h[6, j, c] = dd
        for i in range(7):
            for c in range(3):
                a = h[i, 0, c]
                b = h[i, 1, c]
                cc = h[i, 2, c]
                dd = h[i, 3, c]
                ab = 0.5 * (a + b)
                bc = 0.5 * (b + cc)
                cd = 0.5 * (cc + dd)
                abc = 0.5 * (ab + bc)
                bcd = 0.5 * (bc + cd)
                g[i, 0, c] = a
                g[i, 1, c] = ab
                g[i, 2, c] = abc
                g[i, 3, c] = 0.5 * (abc + bcd)
                g[i, 4, c] = bcd
                g[i, 5, c] = cd
                g[i, 6, c] = dd
        cdp = depth + 1
        for a in range(2):
            for b in range(2):
                nodes += 1
                for c in range(3):
                    lo[c] = np.inf
                    hi[c] = -np.inf
                for i in range(4):
                    for j in range(4):
                        for c in range(3):
                            x = g[3 * a + i, 3 * b + j, c]
                            lo[c] = min(lo[c], x)
                            hi[c] = max(hi[c], x)
                t0, t1 = _slab(lo, hi, o, inv, d)
                if t0 > t1:
                    continue
                if cdp >= max_depth:
                    nres += 1
                    tsum += 0.5 * (t0 + t1)
                    size = 1.0 / (1 << cdp)
                    usum += (2 * iu + a + 0.5) * size
                    vsum += (2 * iv + b + 0.5) * size
                    continue
                for i in range(4):
                    for j in range(4):
                        for c in range(3):
                            stack[sp, i, j, c] = g[3 * a + i, 3 * b + j, c]
                stack_m[sp, 0] = cdp
                stack_m[sp, 1] = 2 * iu + a
                stack_m[sp, 2] = 2 * iv + b
                sp += 1
    return nres, nodes, subs, tsum, usum, vsum


@njit(**JIT)
def baseline_rays(cp, origins, dirs, max_depth, out):
    """Run :func:`baseline_pair` for every ray; ``out`` (R, 6) gets its six returns."""
    ws = baseline_workspace(max_depth)
    for r in range(origins.shape[0]):
        n, nd, sb, ts, us, vs = baseline_pair(cp, origins[r], dirs[r], max_depth, ws)
        out[r, 0] = n
        out[r, 1] = nd
        out[r, 2] = sb
        out[r, 3] = ts
        out[r, 4] = us
        out[r, 5] = vs
