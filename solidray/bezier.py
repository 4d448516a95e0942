"""Bicubic Bezier patches in float64: the basis, evaluation, derivatives, subpatches.

The one home of the patch maths the host side needs (the chip's integer datapath is in
:mod:`solidray.kernel`).  Control points are ``(..., 4, 4, 3)`` ``[i_u, j_v, xyz]`` and
the patch is ``S(u, v) = sum_ij B_i(u) B_j(v) P[i, j]``.  Imports nothing of the project.
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["bernstein", "grid_points", "grid_derivatives", "patch_derivatives", "eval_patch_at",
           "segment_matrix", "subpatch", "unit_direction"]


def unit_direction(v, error=ValueError) -> np.ndarray:
    """A direction given by a caller as a (3,) unit vector: finite, not all zero, else
    ``error`` (a ValueError class) saying so.  Divided by its norm; where that overflows
    or leaves the normal range ((1e308, 1e308, 1e308), 1e-320), scaled by its largest
    component first."""
    try:
        d = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise error(f"direction must be 3 numbers, got {v!r}") from None
    if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.any(d != 0.0):
        raise error(f"direction must be 3 finite numbers, not all zero, got {v!r}")
    with np.errstate(over="ignore", under="ignore"):
        n = np.linalg.norm(d)
    if not (np.isfinite(n) and n >= np.finfo(np.float64).tiny):
        d = d / np.max(np.abs(d))
        n = np.linalg.norm(d)
    return d / n


def bernstein(s):
    """Cubic Bernstein basis and its derivative.

    Parameters
    ----------
    s : (...) float

    Returns
    -------
    b, db : (..., 4) float
    """
    s = np.asarray(s, dtype=np.float64)
    r = 1.0 - s
    b = np.stack([r * r * r, 3.0 * s * r * r, 3.0 * s * s * r, s * s * s], axis=-1)
    db = np.stack([-3.0 * r * r, 3.0 * r * r - 6.0 * s * r, 6.0 * s * r - 3.0 * s * s,
                   3.0 * s * s], axis=-1)
    return b, db


def grid_points(control_points, s, t):
    """Patches on a tensor sample grid.

    Parameters
    ----------
    control_points : (P, 4, 4, 3) float
    s : (a,) float
    t : (b,) float

    Returns
    -------
    (P, a, b, 3) float
    """
    return np.einsum("ai,bj,pijk->pabk", bernstein(s)[0], bernstein(t)[0], control_points,
                     optimize=True)


def grid_derivatives(control_points, s, t):
    """Points and first derivatives of patches on a tensor sample grid.

    Returns
    -------
    S, Ss, St : (P, a, b, 3) float
    """
    bs, dbs = bernstein(s)
    bt, dbt = bernstein(t)
    S = np.einsum("ai,bj,pijk->pabk", bs, bt, control_points, optimize=True)
    Ss = np.einsum("ai,bj,pijk->pabk", dbs, bt, control_points, optimize=True)
    St = np.einsum("ai,bj,pijk->pabk", bs, dbt, control_points, optimize=True)
    return S, Ss, St


@njit(cache=True, nogil=True)
def _eval_patches(cp, index, u, v, S, Su, Sv):
    # Bernstein form of S, dS/du, dS/dv of patch index[k] at (u[k], v[k])
    for k in range(u.shape[0]):
        p = index[k]
        x = u[k]
        y = v[k]
        bu = ((1 - x) ** 3, 3 * x * (1 - x) ** 2, 3 * x * x * (1 - x), x ** 3)
        bv = ((1 - y) ** 3, 3 * y * (1 - y) ** 2, 3 * y * y * (1 - y), y ** 3)
        du = (-3 * (1 - x) ** 2, 3 * (1 - x) ** 2 - 6 * x * (1 - x), 6 * x * (1 - x) - 3 * x * x, 3 * x * x)
        dv = (-3 * (1 - y) ** 2, 3 * (1 - y) ** 2 - 6 * y * (1 - y), 6 * y * (1 - y) - 3 * y * y, 3 * y * y)
        for c in range(3):
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            for i in range(4):
                r0 = 0.0
                r1 = 0.0
                for j in range(4):
                    q = cp[p, i, j, c]
                    r0 += bv[j] * q
                    r1 += dv[j] * q
                s0 += bu[i] * r0
                s1 += du[i] * r0
                s2 += bu[i] * r1
            S[k, c] = s0
            Su[k, c] = s1
            Sv[k, c] = s2


def patch_derivatives(cp, u, v, index=None):
    """Point and first derivatives of patches at scattered parameters.

    Parameters
    ----------
    cp : (n, 4, 4, 3) float
        Control points of the patch of each query, or, with ``index``, of all patches.
    u, v : (n,) float
    index : (n,) int, optional
        Patch of each query in ``cp``.

    Returns
    -------
    S, Su, Sv : (n, 3) float
    """
    cp = np.ascontiguousarray(cp, dtype=np.float64)
    u = np.ascontiguousarray(u, dtype=np.float64).reshape(-1)
    v = np.ascontiguousarray(v, dtype=np.float64).reshape(-1)
    idx = np.arange(u.shape[0]) if index is None else np.ascontiguousarray(index, dtype=np.int64)
    S = np.empty((u.shape[0], 3))
    Su = np.empty_like(S)
    Sv = np.empty_like(S)
    _eval_patches(cp, idx, u, v, S, Su, Sv)
    return S, Su, Sv


def segment_matrix(a, b):
    """(n, 4, 4): rows map a cubic's Bezier control points on [0, 1] to those on [a, b].

    Row k is the blossom of the Bernstein basis at (a, ..., a, b, ..., b) with k b's:
    the control points of the segment are the blossom values ``P(a,a,a), P(a,a,b),
    P(a,b,b), P(b,b,b)``.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    m = np.empty((a.shape[0], 4, 4))
    for k in range(4):
        t1, t2, t3 = [a] * (3 - k) + [b] * k
        r1, r2, r3 = 1.0 - t1, 1.0 - t2, 1.0 - t3
        m[:, k, 0] = r1 * r2 * r3
        m[:, k, 1] = t1 * r2 * r3 + r1 * t2 * r3 + r1 * r2 * t3
        m[:, k, 2] = t1 * t2 * r3 + t1 * r2 * t3 + r1 * t2 * t3
        m[:, k, 3] = t1 * t2 * t3
    return m


def subpatch(control_points, u0, u1, v0, v1) -> np.ndarray:
    """Control points of subpatches ``[u0, u1] x [v0, v1]`` of bicubic patches.

    Parameters
    ----------
    control_points : (n, 4, 4, 3) float
        One patch per subpatch.
    u0, u1, v0, v1 : (n,) float

    Returns
    -------
    (n, 4, 4, 3) float
        The subpatch as a bicubic patch of its own (blossoming, exact up to rounding):
        evaluating it at (s, t) equals evaluating the patch at
        ``(u0 + s (u1 - u0), v0 + t (v1 - v0))``.
    """
    cp = np.asarray(control_points, dtype=np.float64)
    if cp.ndim == 3:
        cp = cp[None]
    mu = segment_matrix(u0, u1)
    mv = segment_matrix(v0, v1)
    return np.einsum("nki,nlj,nijc->nklc", mu, mv, cp, optimize=True)


@njit(cache=True, nogil=True, inline="always")
def eval_patch_at(cp, p, x, y):
    """S, dS/du, dS/dv of one patch at one (u, v), for compiled callers.

    The same operations in the same order as :func:`patch_derivatives` (bit for bit), the
    three coordinates interleaved; inlined into the caller, and returning scalars, so that
    a call costs no reference counting.

    Parameters
    ----------
    cp : (P, 4, 4, 3) float
    p : int
        Patch index in ``cp``.
    x, y : float
        u and v.

    Returns
    -------
    tuple of 9 float
        ``Sx, Sy, Sz, Sux, Suy, Suz, Svx, Svy, Svz``.
    """
    bu = ((1 - x) ** 3, 3 * x * (1 - x) ** 2, 3 * x * x * (1 - x), x ** 3)
    bv = ((1 - y) ** 3, 3 * y * (1 - y) ** 2, 3 * y * y * (1 - y), y ** 3)
    du = (-3 * (1 - x) ** 2, 3 * (1 - x) ** 2 - 6 * x * (1 - x), 6 * x * (1 - x) - 3 * x * x, 3 * x * x)
    dv = (-3 * (1 - y) ** 2, 3 * (1 - y) ** 2 - 6 * y * (1 - y), 6 * y * (1 - y) - 3 * y * y, 3 * y * y)
    s0x = s0y = s0z = 0.0
    s1x = s1y = s1z = 0.0
    s2x = s2y = s2z = 0.0
    for i in range(4):
        r0x = r0y = r0z = 0.0
        r1x = r1y = r1z = 0.0
        for j in range(4):
            qx = cp[p, i, j, 0]
            qy = cp[p, i, j, 1]
            qz = cp[p, i, j, 2]
            r0x += bv[j] * qx
            r0y += bv[j] * qy
            r0z += bv[j] * qz
            r1x += dv[j] * qx
            r1y += dv[j] * qy
            r1z += dv[j] * qz
        s0x += bu[i] * r0x
        s0y += bu[i] * r0y
        s0z += bu[i] * r0z
        s1x += du[i] * r0x
        s1y += du[i] * r0y
        s1z += du[i] * r0z
        s2x += bu[i] * r1x
        s2y += bu[i] * r1y
        s2z += bu[i] * r1z
    return s0x, s0y, s0z, s1x, s1y, s1z, s2x, s2y, s2z
