"""Independent references for the tests: nothing here imports solidray.

Bicubic Bezier evaluation in the Bernstein basis, exact ray/patch intersections by dense
seeding plus Newton (refined in mpmath at 50 digits), and test patches and solids.
"""
from __future__ import annotations

import mpmath
import numpy as np

_BINOM = np.array([1.0, 3.0, 3.0, 1.0])


def bernstein(t):
    """(..., 4) cubic Bernstein values, and their derivatives, at t (...) float."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    k = np.arange(4)
    b = _BINOM * t ** k * (1 - t) ** (3 - k)
    # d/dt of B_k = 3 (B_{k-1}^2 - B_k^2) in degree 2
    t2 = t[..., 0]
    b2 = np.stack([(1 - t2) ** 2, 2 * t2 * (1 - t2), t2 ** 2], axis=-1)
    db = np.zeros(b.shape)
    db[..., 0] = -3 * b2[..., 0]
    db[..., 1] = 3 * (b2[..., 0] - b2[..., 1])
    db[..., 2] = 3 * (b2[..., 1] - b2[..., 2])
    db[..., 3] = 3 * b2[..., 2]
    return b, db


def evaluate(P, u, v):
    """Point, dS/du, dS/dv of patch P (4, 4, 3) at u, v (n,) -> three (n, 3) arrays."""
    bu, dbu = bernstein(u)
    bv, dbv = bernstein(v)
    S = np.einsum("ni,nj,ijc->nc", bu, bv, P)
    Su = np.einsum("ni,nj,ijc->nc", dbu, bv, P)
    Sv = np.einsum("ni,nj,ijc->nc", bu, dbv, P)
    return S, Su, Sv


def _mp_points(P):
    """The 48 control points as mpmath numbers (float64 values are exact there)."""
    return [[[mpmath.mpf(float(P[i, j, c])) for c in range(3)] for j in range(4)]
            for i in range(4)]


def _mp_eval(Pm, u, v):
    """S, S_u, S_v at (u, v) in mpmath's working precision; ``Pm`` from :func:`_mp_points`.
    (The binomials are the integers 1, 3, 3, 1, and each basis product is formed once per
    (i, j): the same values to the working precision as the term-by-term sum.)"""
    def b(t):
        return [(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t ** 2 * (1 - t), t ** 3]

    def db(t):
        b2 = [(1 - t) ** 2, 2 * t * (1 - t), t ** 2]
        return [-3 * b2[0], 3 * (b2[0] - b2[1]), 3 * (b2[1] - b2[2]), 3 * b2[2]]

    bu, bv, dbu, dbv = b(u), b(v), db(u), db(v)
    S = [mpmath.mpf(0)] * 3
    Su = [mpmath.mpf(0)] * 3
    Sv = [mpmath.mpf(0)] * 3
    for i in range(4):
        for j in range(4):
            w, wu, wv = bu[i] * bv[j], dbu[i] * bv[j], bu[i] * dbv[j]
            p = Pm[i][j]
            for c in range(3):
                S[c] += w * p[c]
                Su[c] += wu * p[c]
                Sv[c] += wv * p[c]
    return S, Su, Sv


def ray_patch_roots(P, o, d, seeds=24, slack=1e-9):
    """All intersections of the ray o + t d (t >= 0; d need not be unit) with patch P.

    Dense seeding on a ``seeds x seeds`` grid in (u, v), Newton in float64 on
    F(u, v, t) = S(u, v) - o - t d, then 30 Newton steps in mpmath at 50 digits for the
    converged ones; roots with (u, v) in [0, 1]^2 (within ``slack``) and t >= 0 are kept,
    duplicates merged.  Tangential roots (singular Jacobian) are kept when the residual
    vanishes even if Newton converges slowly.

    Returns
    -------
    (k, 3) float : rows (u, v, t), t along the *unit* direction.
    """
    o = np.asarray(o, float)
    d = np.asarray(d, float)
    dn = d / np.linalg.norm(d)
    g = (np.arange(seeds) + 0.5) / seeds
    uu, vv = np.meshgrid(g, g, indexing="ij")
    u = uu.ravel().copy()
    v = vv.ravel().copy()
    S, _, _ = evaluate(P, u, v)
    t = (S - o) @ dn
    # (a seed stops once its step is zero: Newton would only repeat it)
    act = np.arange(u.size)
    for _ in range(60):
        if act.size == 0:
            break
        S, Su, Sv = evaluate(P, u[act], v[act])
        F = S - o - t[act, None] * dn
        J = np.stack([Su, Sv, -np.broadcast_to(dn, Su.shape)], axis=-1)
        with np.errstate(all="ignore"):
            det = np.linalg.det(J)
            ok = np.abs(det) > 1e-300
            delta = np.zeros((act.size, 3))
            delta[ok] = np.linalg.solve(J[ok], F[ok][..., None])[..., 0]
        u1 = np.clip(u[act] - delta[:, 0], -0.5, 1.5)
        v1 = np.clip(v[act] - delta[:, 1], -0.5, 1.5)
        t1 = t[act] - delta[:, 2]
        moved = (u1 != u[act]) | (v1 != v[act]) | (t1 != t[act])
        u[act], v[act], t[act] = u1, v1, t1
        act = act[moved]
    S, Su, Sv = evaluate(P, u, v)
    scale = max(np.abs(P).max(), np.abs(o).max(), 1.0)
    res = np.linalg.norm(S - o - t[:, None] * dn, axis=1)
    keep = (res < 1e-9 * scale) & (u > -slack) & (u < 1 + slack) & (v > -slack) & (v < 1 + slack) & (t >= -1e-12 * scale)
    roots = []
    for ui, vi, ti in zip(u[keep], v[keep], t[keep]):
        if any(abs(ui - r[0]) < 1e-7 and abs(vi - r[1]) < 1e-7 for r in roots):
            continue
        roots.append(_refine(P, o, dn, ui, vi, ti))
    out = np.array(roots, float).reshape(-1, 3)
    if out.size:
        out[:, :2] = np.clip(out[:, :2], 0.0, 1.0)
    return out


def ray_misses_hull_box(P, o, d, pad_rel=1e-8):
    """Whether the half-line o + t d (t >= 0) clearly misses the box of P's control points.

    A Bezier patch lies in the convex hull of its control points, hence in their box; the
    box is padded by ``pad_rel`` of the scale :func:`ray_patch_roots` accepts roots at
    (its residual 1e-9 of it), so a True here means that function would return no root.
    A cheap filter for tests that search many ray/patch pairs.
    """
    o = np.asarray(o, float)
    d = np.asarray(d, float) / np.linalg.norm(d)
    scale = max(np.abs(P).max(), np.abs(o).max(), 1.0)
    lo = P.reshape(-1, 3).min(axis=0) - pad_rel * scale
    hi = P.reshape(-1, 3).max(axis=0) + pad_rel * scale
    t0, t1 = 0.0, np.inf
    for c in range(3):
        if d[c] == 0.0:
            if not lo[c] <= o[c] <= hi[c]:
                return True
            continue
        a, b = (lo[c] - o[c]) / d[c], (hi[c] - o[c]) / d[c]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    # (widened by a relative 1e-12: the float slab test's own rounding)
    return t0 > t1 * (1.0 + 1e-12) + 1e-12 * scale


def _refine(P, o, dn, u, v, t):
    with mpmath.workdps(50):
        x = [mpmath.mpf(float(u)), mpmath.mpf(float(v)), mpmath.mpf(float(t))]
        om = [mpmath.mpf(float(c)) for c in o]
        dm = [mpmath.mpf(float(c)) for c in dn]
        tiny = mpmath.mpf(10) ** -40 * max(1.0, float(np.abs(P).max()), float(np.abs(o).max()))
        Pm = _mp_points(P)
        for _ in range(30):
            S, Su, Sv = _mp_eval(Pm, x[0], x[1])
            F = [S[c] - om[c] - x[2] * dm[c] for c in range(3)]
            if max(abs(f) for f in F) < tiny:   # a root to the working precision
                break
            J = [[Su[c], Sv[c], -dm[c]] for c in range(3)]
            dx = _solve3(J, F)
            if dx is None:   # singular Jacobian (tangency, collapsed patch): keep x
                break
            x = [x[k] - dx[k] for k in range(3)]
            if max(abs(dx[k]) for k in range(3)) < mpmath.mpf(10) ** -40:
                break
        return [float(x[0]), float(x[1]), float(x[2])]


def _det3(A):
    return (A[0][0] * (A[1][1] * A[2][2] - A[1][2] * A[2][1])
            - A[0][1] * (A[1][0] * A[2][2] - A[1][2] * A[2][0])
            + A[0][2] * (A[1][0] * A[2][1] - A[1][1] * A[2][0]))


def _solve3(A, b):
    """Cramer's rule for a 3x3 mpmath system; None when A is singular to the working
    precision (|det| below 10^-(dps-5) times the product of the column norms).

    mpmath's own ``lu_solve`` is not used here: on a matrix with an exactly zero column and
    tiny non-zero entries elsewhere it fails inside its pivot search with a TypeError
    instead of reporting the singularity (mpmath 1.3; 1.4 has the guard)."""
    det = _det3(A)
    cols = [mpmath.sqrt(sum(A[r][c] ** 2 for r in range(3))) for c in range(3)]
    scale = cols[0] * cols[1] * cols[2]
    if scale == 0 or abs(det) <= mpmath.mpf(10) ** (5 - mpmath.mp.dps) * scale:
        return None
    out = []
    for c in range(3):
        Ac = [[b[r] if k == c else A[r][k] for k in range(3)] for r in range(3)]
        out.append(_det3(Ac) / det)
    return out


def subpatch(P, u0, u1, v0, v1):
    """Control points of the subpatch [u0, u1] x [v0, v1] of P, by blossoming in float64."""
    def curve_sub(c, a, b):
        # c: (4, ...) Bezier control points; returns control points on [a, b]
        def blossom(t1, t2, t3):
            pts = list(c)
            for tt in (t1, t2, t3):
                pts = [(1 - tt) * pts[k] + tt * pts[k + 1] for k in range(len(pts) - 1)]
            return pts[0]
        return np.array([blossom(a, a, a), blossom(a, a, b), blossom(a, b, b), blossom(b, b, b)])
    Q = curve_sub(P, u0, u1)
    Q = np.swapaxes(curve_sub(np.swapaxes(Q, 0, 1), v0, v1), 0, 1)
    return Q


def bulged_patch(rng=None, bulge=0.3, size=1.0):
    """A moderately curved patch over [0, size]^2 with a bump, optionally randomized."""
    g = np.linspace(0, size, 4)
    P = np.zeros((4, 4, 3))
    for i in range(4):
        for j in range(4):
            P[i, j] = [g[i], g[j], bulge * size * (1.0 if 0 < i < 3 and 0 < j < 3 else 0.0)]
    if rng is not None:
        P += rng.normal(scale=0.08 * size, size=P.shape)
    return P


def flat_patch(corner, du, dv):
    """A planar bilinear patch as a bicubic: corner + s du + t dv."""
    s = np.linspace(0, 1, 4)
    return (np.asarray(corner, float)[None, None, :] + s[:, None, None] * np.asarray(du, float)
            + s[None, :, None] * np.asarray(dv, float))


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def revolution_moments(r, z, dz, w, theta0, theta1):
    """Exact moments of a solid of revolution about the z axis: the region between the
    axis and a profile curve r(s), z(s) in the (r, z) half-plane, turned from angle
    theta0 to theta1 (x = r cos, y = r sin).

    The region's integrals come from Green's theorem, ``int int r^a z^b dr dz =
    int r^(a+1) / (a+1) z^b dz`` along the curve (the other sides of the region, on the
    axis or at constant z, add nothing), sampled by the caller with a Gauss rule per
    polynomial span of the curve (``w`` its weights, ``dz`` = z'(s)); the angle integrals
    are in closed form.  Returns (V, first moments (3,), second moments (3, 3)) about the
    origin.
    """
    def J(a, b):
        return float(np.sum(w * r ** (a + 1) / (a + 1) * z ** b * dz))

    t0, t1 = theta0, theta1
    span = t1 - t0
    c1 = np.sin(t1) - np.sin(t0)
    s1 = np.cos(t0) - np.cos(t1)
    cc = span / 2 + (np.sin(2 * t1) - np.sin(2 * t0)) / 4
    ss = span / 2 - (np.sin(2 * t1) - np.sin(2 * t0)) / 4
    cs = (np.sin(t1) ** 2 - np.sin(t0) ** 2) / 2
    V = span * J(1, 0)
    m1 = np.array([c1 * J(2, 0), s1 * J(2, 0), span * J(1, 1)])
    xx, yy, zz = cc * J(3, 0), ss * J(3, 0), span * J(1, 2)
    xy, xz, yz = cs * J(3, 0), c1 * J(2, 1), s1 * J(2, 1)
    return V, m1, np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
