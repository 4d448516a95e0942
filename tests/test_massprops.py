"""Tests of solidray.massprops: the adaptive quadrature against exact references, raw patch
solids against the divergence theorem (written here, independent of solidray), STEP models
against OCCT, the error estimate against the actual error, determinism, and the CLI.

Budget: at the default tolerance 1e-6 every model that meets the targets is compared with
OCCT here (1-7 s each, loft 15 s); a model too slow for the suite would be listed in
``DEFAULT_SLOW`` and run with ``SOLIDRAY_SLOW_TESTS=1``; those that do not meet them are
strict xfails with the figures measured by ``python bench/massprops.py``.  The other model comparisons run at a coarse tolerance where the
estimate must still bound the error.
"""
from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from solidray import cli, tolerances
from solidray.cad_import import load_step
from solidray.massprops import (DIRECTION, EmptySolidError, InconsistentSolidError,
                                integrate_rays, mass_properties, ray_frame)

from solids import bulged_cube, bulged_cube_volume, flip, torus

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
REF = json.loads((MODELS / "reference.json").read_text())


# ---------------------------------------------------------------------------------------
# Independent references


def gauss_grid(P, n):
    """Points and derivatives of patches ``P (p, 4, 4, 3)`` on an n x n Gauss-Legendre
    grid of [0, 1]^2 (Bernstein basis written here): S, Su, Sv (p, n, n, 3) and the
    weights (1, n, n)."""
    x, w = np.polynomial.legendre.leggauss(n)
    x = 0.5 * (x + 1)
    w = 0.5 * w
    k = np.arange(4)
    B = np.array([1, 3, 3, 1.0]) * x[:, None] ** k * (1 - x[:, None]) ** (3 - k)
    b2 = np.stack([(1 - x) ** 2, 2 * x * (1 - x), x ** 2], axis=1)
    dB = np.stack([-3 * b2[:, 0], 3 * (b2[:, 0] - b2[:, 1]), 3 * (b2[:, 1] - b2[:, 2]),
                   3 * b2[:, 2]], axis=1)
    S = np.einsum("ai,bj,pijc->pabc", B, B, P)
    Su = np.einsum("ai,bj,pijc->pabc", dB, B, P)
    Sv = np.einsum("ai,bj,pijc->pabc", B, dB, P)
    return S, Su, Sv, np.einsum("a,b->ab", w, w)[None]


def divergence_moments(P, n=10):
    """Volume, first moments (3,) and second moments (3, 3) of a closed outward patch set,
    by the divergence theorem with n x n Gauss-Legendre points per patch.

    int x_i x_j dV = surface integral of (x_i^2 x_j / 2) n_i (i != j), int x_i^2 dV of
    (x_i^3 / 3) n_i, int x_i dV of (x_i^2 / 2) n_i, V of x n_x.  The integrands have degree
    <= 3 * 3 + 5 = 14 per variable on a bicubic patch: n = 10 (exact to degree 19) is exact.
    """
    S, Su, Sv, W = gauss_grid(P, n)
    N = np.cross(Su, Sv)

    def integ(f):
        return float((f * W).sum())

    V = integ(S[..., 0] * N[..., 0])
    m1 = np.array([integ(S[..., i] ** 2 / 2 * N[..., i]) for i in range(3)])
    m2 = np.zeros((3, 3))
    for i in range(3):
        m2[i, i] = integ(S[..., i] ** 3 / 3 * N[..., i])
        for j in range(3):
            if i != j:
                m2[i, j] = integ(S[..., i] ** 2 * S[..., j] / 2 * N[..., i])
    return V, m1, m2


def central(V, m1, m2):
    """(V, centre (3,), inertia about the centre (3, 3), OCCT convention)."""
    c = m1 / V
    C = m2 - V * np.outer(c, c)
    return V, c, np.trace(C) * np.eye(3) - C


def check_against(p, V, c, I, diag):
    """Actual errors of SolidProperties p and its estimates, in the relative forms."""
    lmax = float(np.linalg.eigvalsh(I).max())
    err = {"volume": abs(p.volume - V), "center_of_mass": float(np.linalg.norm(p.center_of_mass - c)),
           "inertia": float(np.linalg.norm(p.inertia - I))}
    est = {k: p.error_estimate[k] for k in err}
    rel = {"volume": err["volume"] / V, "center_of_mass": err["center_of_mass"] / diag,
           "inertia": err["inertia"] / lmax}
    return err, est, rel


# ---------------------------------------------------------------------------------------
# The quadrature alone, on analytic chords (stand-in casters)


def sphere_caster(frame, center, r):
    d = frame.axes[2]

    def cast(a, b):
        o = frame.origins(a, b)
        oc = o - center
        bq = oc @ d
        disc = bq * bq - (oc * oc).sum(axis=1) + r * r
        hit = disc > 0
        s = np.sqrt(np.where(hit, disc, 0.0))
        t0 = -bq - s + frame.t_start
        t1 = -bq + s + frame.t_start
        L = np.where(hit, t1 - t0, 0.0)
        T = np.column_stack([L, 0.5 * L * (t0 + t1), L * (t0 * t0 + t0 * t1 + t1 * t1) / 3])
        faces = np.full((a.shape[0], 16), -1, np.int64)
        faces[hit, :2] = 0      # one face, entered and left
        return SimpleNamespace(T=T, sig=hit.astype(np.int64), bad=np.zeros(a.shape[0], bool),
                               bounds=np.zeros((a.shape[0], 3, 3)), inconsistent=0, repaired=0,
                               ncross=2 * hit.astype(np.int64), faces=faces)

    return cast


def _sphere_frame():
    """A sphere (centre, radius), the ray frame of its box, its volume and exact moments.

    The moments are in the ray frame about the frame centre (= the sphere's centre): the
    first vanish, the second are V r^2 / 5."""
    c = np.array([3.0, -2.0, 1.0])
    r = 2.0
    corners = np.array([[c[0] + sx * r, c[1] + sy * r, c[2] + sz * r]
                        for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    V = 4 / 3 * math.pi * r ** 3
    exact = np.zeros(10)
    exact[0] = V
    exact[4:7] = V * r * r / 5
    return c, r, ray_frame(corners), V, exact


@pytest.mark.parametrize("tol", [1e-2, 1e-3])
def test_quadrature_sphere_chords(tol):
    c, r, fr, V, exact = _sphere_frame()
    q = integrate_rays(sphere_caster(fr, c, r), fr, tol)
    assert q.converged
    err = np.abs(q.moments - exact)
    est = q.errors["quadrature"]
    assert err[0] <= est[0] and err[0] <= tol * V
    assert np.all(err[4:7] <= est[4:7])
    assert np.all(err[1:4] <= tol * V * fr.diag)


@pytest.mark.parametrize("singular", [False, True])
def test_quadrature_sphere_fine(singular):
    # 1e-5: the silhouette clips empty cells between their corner rays (found only by the
    # hidden-structure test), and the fold model's own uncertainty must be charged
    c, r, fr, V, exact = _sphere_frame()
    q = integrate_rays(sphere_caster(fr, c, r), fr, 1e-5, singular=singular,
                       max_rays=2_000_000)
    assert q.converged
    err = np.abs(q.moments - exact)
    est = q.errors["quadrature"]
    assert np.all(err[[0, 4, 5, 6]] <= est[[0, 4, 5, 6]])
    assert err[0] <= 1e-5 * V
    if singular:
        assert q.modelled[2] > 0           # fold models were used


def shell_caster(frame, center, R, r):
    """A hollow sphere (outer radius R, inner r): rays that cross the outer sphere only
    (faces 0, 0) or both (0, 1, 1, 0: the inner face, 1, entered and left inside)."""
    d = frame.axes[2]

    def sums(t0, t1, m):
        L = np.where(m, t1 - t0, 0.0)
        return np.column_stack([L, 0.5 * L * (t0 + t1), L * (t0 * t0 + t0 * t1 + t1 * t1) / 3])

    def cast(a, b):
        o = frame.origins(a, b)
        oc = o - center
        bq = oc @ d
        q2 = (oc * oc).sum(axis=1)
        do, di = bq * bq - q2 + R * R, bq * bq - q2 + r * r
        ho, hi = do > 0, di > 0
        so, si = np.sqrt(np.where(ho, do, 0.0)), np.sqrt(np.where(hi, di, 0.0))
        T = (sums(-bq - so + frame.t_start, -bq + so + frame.t_start, ho)
             - sums(-bq - si + frame.t_start, -bq + si + frame.t_start, hi & ho))
        both = ho & hi
        faces = np.full((a.shape[0], 16), -1, np.int64)
        faces[ho & ~hi, :2] = 0
        faces[both, :4] = [0, 1, 1, 0]
        return SimpleNamespace(T=T, sig=np.where(both, 2, ho.astype(np.int64)),
                               bad=np.zeros(a.shape[0], bool),
                               bounds=np.zeros((a.shape[0], 3, 3)), inconsistent=0, repaired=0,
                               ncross=np.where(both, 4, 2 * ho.astype(np.int64)), faces=faces)

    return cast


def test_thin_shell_folds_on_a_curved_chord():
    """A spherical shell 3% of its radius thick: next to the inner silhouette the rays that
    miss the hollow (B) have a chord still curved by the outer silhouette nearby, so the
    fold model extends B's ray sums into the hollow's side as quadratics where B's rays pin
    them down (a plane's misfit was charged as the fold line's uncertainty: 339k rays at
    1e-4, now 260k, and 1.00M at 1e-5, now 721k).  The estimate must still hold."""
    c, R = np.array([3.0, -2.0, 1.0]), 2.0
    r = 0.97 * R
    corners = np.array([[c[0] + sx * R, c[1] + sy * R, c[2] + sz * R]
                        for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    fr = ray_frame(corners)
    V = 4 / 3 * math.pi * (R ** 3 - r ** 3)
    exact = np.zeros(10)
    exact[0] = V
    exact[4:7] = 4 / 3 * math.pi * (R ** 5 - r ** 5) / 5
    q = integrate_rays(shell_caster(fr, c, R, r), fr, 1e-4, max_rays=600_000)
    assert q.converged and q.modelled[2] > 0        # fold models were used
    err = np.abs(q.moments - exact)
    est = q.errors["quadrature"]
    assert np.all(err[[0, 4, 5, 6]] <= est[[0, 4, 5, 6]])
    assert err[0] <= 1e-4 * V and q.rays < 300_000


@pytest.mark.parametrize("kind", [1, 2])
def test_model_integral_against_brute_force(kind):
    from solidray.massprops import _gauss, _model_integral, _model_value, _poly
    l = np.array([0.3, 0.9, -0.55])          # L = 0.3 + 0.9 a - 0.55 b
    # cubics in the cell coordinates x = (a - 0.1) / 0.6, y = (b + 0.2) / 0.5
    c = np.array([[1.0, 0.2, -0.1, 0.3, -0.2, 0.1, 0.05, -0.1, 0.2, 0.15],
                  [0.5, -0.3, 0.7, -0.1, 0.4, 0.2, 0.1, 0.0, -0.3, 0.1],
                  [2.0, 0.1, 0.4, 0.2, 0.1, -0.3, -0.2, 0.1, 0.05, 0.3]])
    nrm = np.array([0.1, -0.2, 0.6, 0.5])
    a0, a1, b0, b1 = -0.7, 0.4, -0.2, 0.9
    gx, gw = _gauss(8)
    out = np.zeros(10)
    _model_integral(kind, l, c, nrm, a0, a1, b0, b1, gx, gw, out)
    # brute force: midpoint rule on a fine grid (the line cuts it: ~1e-6 relative)
    m = 2000
    a = a0 + (np.arange(m) + 0.5) / m * (a1 - a0)
    b = b0 + (np.arange(m) + 0.5) / m * (b1 - b0)
    A, B = np.meshgrid(a, b, indexing="ij")
    L = l[0] + l[1] * A + l[2] * B
    phi = np.where(L > 0, 1.0 if kind == 1 else np.sqrt(np.maximum(L, 0)), 0.0)
    X, Y = (A - nrm[0]) / nrm[2], (B - nrm[1]) / nrm[3]
    mono = [np.ones_like(X), X, Y, X * X, X * Y, Y * Y, X ** 3, X * X * Y, X * Y * Y, Y ** 3]
    g = [phi * sum(c[k, j] * mono[j] for j in range(10)) for k in range(3)]
    rows = [g[0], A * g[0], B * g[0], g[1], A * A * g[0], B * B * g[0], g[2], A * B * g[0],
            A * g[1], B * g[1]]
    da = (a1 - a0) * (b1 - b0) / m / m
    ref = np.array([x.sum() * da for x in rows])
    assert np.allclose(out, ref, rtol=2e-5, atol=2e-6)
    assert _model_value(kind, l, c, nrm, 0.0, 0.0)[0] == (1.0 if kind == 1 else math.sqrt(0.3))
    assert _poly(c[1], 0.3, -0.4) == pytest.approx(sum(c[1, j] * v for j, v in enumerate(
        [1, 0.3, -0.4, 0.09, -0.12, 0.16, 0.027, -0.036, 0.048, -0.064])), rel=1e-14)


def _cell_poly(p, sx, sy, f):
    """The cubic ``p`` (10,) of cell coordinates re-expressed in those of the sub-cell
    x = sx + f u, y = sy + f v (exactly: a least-squares fit to a 5 x 5 grid)."""
    from solidray.massprops import _poly
    uv = [(u, v) for u in np.linspace(-1, 1, 5) for v in np.linspace(-1, 1, 5)]
    M = np.array([[1, u, v, u * u, u * v, v * v, u ** 3, u * u * v, u * v * v, v ** 3]
                  for u, v in uv])
    vals = np.array([_poly(p, sx + f * u, sy + f * v) for u, v in uv])
    return np.linalg.lstsq(M, vals, rcond=None)[0]


@pytest.mark.parametrize("lq", [
    [1.0, 0.0, 0.0, -1.2, 0.0, -1.2],       # a disc inside the cell
    [0.2, 1.0, 0.3, 0.0, 0.0, 0.0],         # a line (the plane model)
    [-0.25, -1.26, -0.11, -0.65, 0.08, -2.04],   # an ellipse cut by the sides
    [0.07, -0.67, 0.50, 1.52, 1.16, -1.11],  # a hyperbola
    [-0.02, 0.0, 0.0, 1.0, 0.0, 0.5],       # Q > 0 outside a small ellipse
    [1e-6, 0.0, 0.8, 1.0, 0.0, 0.0],        # nearly tangent to a line of the rule
])
@pytest.mark.parametrize("root", [True, False])
def test_conic_integral_against_its_subdivision_and_brute_force(lq, root):
    """A model on a conic (a fold's sqrt(Q_+), ``root``, or a kink's [Q > 0]): its integral over a cell against the sum over its 4^4 sub-cells
    (each integrated the same way, so that its singular points sit elsewhere) and a
    midpoint rule.  Measured: 1e-13 to 3e-10 of the largest moment where Q is concave
    (A < 0) or a plane, 1e-9 where it is convex (where two roots meet the inner integral
    has a (y - y0) log|y - y0| term, which the square-root variable does not smooth)."""
    from solidray.massprops import _conic_integral, _gauss, _poly
    rng = np.random.default_rng(11)
    q = np.zeros(10)
    q[:6] = lq
    c = rng.normal(size=(3, 10))
    c[:, 6:] = 0.0
    nrm = np.array([0.3, -0.2, 0.6, 0.4])
    gx, gw = _gauss(tolerances.MASSPROPS_MODEL_GAUSS)
    one = np.zeros(10)
    _conic_integral(q, c, nrm, gx, gw, one, root)
    n = 16
    f = 1.0 / n
    fine = np.zeros(10)
    for i in range(n):
        for j in range(n):
            sx, sy = -1 + f * (2 * i + 1), -1 + f * (2 * j + 1)
            sub = np.array([nrm[0] + nrm[2] * sx, nrm[1] + nrm[3] * sy, nrm[2] * f,
                            nrm[3] * f])
            _conic_integral(_cell_poly(q, sx, sy, f),
                           np.array([_cell_poly(c[k], sx, sy, f) for k in range(3)]), sub,
                           gx, gw, fine, root)
    scale = np.abs(fine).max()
    assert scale > 0
    assert np.abs(one - fine).max() <= 1e-8 * scale
    m = 1000
    x = -1 + (np.arange(m) + 0.5) / m * 2
    X, Y = np.meshgrid(x, x, indexing="ij")
    mono = [np.ones_like(X), X, Y, X * X, X * Y, Y * Y]
    Q = sum(q[k] * mono[k] for k in range(6))
    phi = np.sqrt(np.maximum(Q, 0.0)) if root else (Q > 0).astype(float)
    g = [phi * sum(c[k, j] * mono[j] for j in range(6)) for k in range(3)]
    A, B = nrm[0] + nrm[2] * X, nrm[1] + nrm[3] * Y
    rows = [g[0], A * g[0], B * g[0], g[1], A * A * g[0], B * B * g[0], g[2], A * B * g[0],
            A * g[1], B * g[1]]
    brute = np.array([r.sum() for r in rows]) * 4.0 / m / m * nrm[2] * nrm[3]
    # (the midpoint rule across the conic: its error ~ the cells it cuts, h^2 each, x a
    # jump in [Q > 0]'s case, a square root's in the fold's)
    assert np.abs(one - brute).max() <= (2e-5 if root else 1e-4) * scale


def test_fit_poly_recovers_cubics_and_refuses_thin_strips():
    from solidray.massprops import _fit_poly, _poly
    rng = np.random.default_rng(7)
    x, y = rng.uniform(-1, 1, 45), rng.uniform(-1, 1, 45)
    c = rng.normal(size=10)
    v = np.array([_poly(c, a, b) for a, b in zip(x, y)])
    pivot = tolerances.MASSPROPS_MODEL_PIVOT_MIN
    got, ok = _fit_poly(x, y, v, np.ones(45, bool), 3, pivot)
    assert ok and np.allclose(got, c, rtol=0, atol=1e-10)
    c2 = c.copy()
    c2[6:] = 0.0
    v2 = np.array([_poly(c2, a, b) for a, b in zip(x, y)])
    got, ok = _fit_poly(x, y, v2, x > 0, 2, pivot)   # a half: 6 coefficients
    assert ok and np.allclose(got, c2, rtol=0, atol=1e-10)
    # too few rays, and rays on one column (x^2 not pinned down), are refused
    assert not _fit_poly(x, y, v, x > 0.8, 3, pivot)[1]
    col = np.full(45, 0.5)
    assert not _fit_poly(col, y, v, np.ones(45, bool), 2, pivot)[1]


def _cell_nodes():
    """A cell's 45 value rays in cell coordinates [-1, 1]: its own 3 x 3 Gauss points, then
    its four children's (the layout :func:`_singular_corrections` takes)."""
    from solidray.massprops import _gauss
    g = 2.0 * _gauss(3)[0] - 1.0
    own = [(a, b) for a in g for b in g]
    kids = [((a + 2 * i - 1) / 2, (b + 2 * j - 1) / 2) for i in (0, 1) for j in (0, 1)
            for a in g for b in g]
    x, y = np.array(own + kids).T
    return x, y


@pytest.mark.parametrize("normal", [(0.0, 1.0), (0.05, 1.0), (0.2, 1.0), (0.3, 1.0),
                                    (1.0, -0.2)])
def test_across_pinned_needs_three_rows_across_the_line(normal):
    """A kink side is checked for curvature across its line only where its rays stand in
    three rows or more: the strip of the two top rows of the cell's value rays (the flat
    half ellipsoid's grazed rim: the entered side two rows wide) is refused, whether the
    line runs along the rows or slants across them (a slanted strip spreads across the
    line only by running along it: a reviewer's catch, the first version took a strip
    slanted by 11 degrees); three rows, and the cell's other side, pass."""
    from solidray.massprops import _across_pinned
    x, y = _cell_nodes()
    g1, g2 = normal
    pivot = tolerances.MASSPROPS_MODEL_PIVOT_MIN
    if abs(g1) < abs(g2):                     # rows of the grid: y = const
        rows = np.unique(y)[::-1]
        two, three = y >= rows[1], y >= rows[2]
        side = y < rows[2]
    else:                                     # columns: x = const
        rows = np.unique(x)[::-1]
        two, three = x >= rows[1], x >= rows[2]
        side = x < rows[2]
    assert np.unique(y[two] if abs(g1) < abs(g2) else x[two]).size == 2
    assert not _across_pinned(x, y, two, g1, g2, pivot)
    assert _across_pinned(x, y, three, g1, g2, pivot)
    assert _across_pinned(x, y, side, g1, g2, pivot)
    assert not _across_pinned(x, y, x > 10.0, g1, g2, pivot)       # no rays at all
    assert not _across_pinned(x, y, np.ones(45, bool), 0.0, 0.0, pivot)   # no line


def test_planar_side_reads_every_face_crossed():
    """:func:`_planar_side`: true only when every face the ray crosses is flagged planar
    (unknown faces, -1 or beyond the flags, and rays with more crossings than stored are
    not)."""
    from solidray.massprops import _planar_side
    faces = np.array([[[0, 2, -1], [0, 1, -1], [3, 2, -1], [0, 2, 2]]], np.int64)
    nc = np.array([[2, 2, 2, 4]], np.int64)
    flags = np.array([True, False, True])
    assert _planar_side(faces, nc, 0, 0, flags)
    assert not _planar_side(faces, nc, 0, 1, flags)      # face 1 is curved
    assert not _planar_side(faces, nc, 0, 2, flags)      # face 3 is not known
    assert not _planar_side(faces, nc, 0, 3, flags)      # 4 crossings, 3 stored
    assert not _planar_side(faces, nc, 0, 0, None)


def _kink_cell(exit1, exit2, cell=(0.1, 0.5, 0.2, 0.6)):
    """A cell's 45 rays (its own 3 x 3 Gauss points, then its children's) through a solid
    entered at t = 0 and left through face 1 or face 2, whichever is nearer (t =
    exit1(a, b), exit2(a, b), vectorized), as :func:`_singular_corrections` takes them,
    with the exact moments over the cell (per b, Gauss on the a-intervals between the
    roots of exit1 - exit2, found on a fine grid and polished)."""
    from solidray.massprops import _gauss
    gx3, gw3 = _gauss(3)
    a0, a1, b0, b1 = cell

    def rule(r):
        ra, rb, w = [], [], []
        for (s0, s1, t0, t1) in r:
            for i in range(3):
                for j in range(3):
                    ra.append(s0 + (s1 - s0) * gx3[i])
                    rb.append(t0 + (t1 - t0) * gx3[j])
                    w.append((s1 - s0) * (t1 - t0) * gw3[i] * gw3[j])
        return ra, rb, w

    am, bm = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
    kids = [(a0, am, b0, bm), (a0, am, bm, b1), (am, a1, b0, bm), (am, a1, bm, b1)]
    ra, rb, w = (np.concatenate(v) for v in zip(*[rule([r]) for r in [cell] + kids]))
    ra, rb, w = (np.asarray(v, float) for v in (ra, rb, w))
    e1, e2 = exit1(ra, rb), exit2(ra, rb)
    te = np.minimum(e1, e2)
    T = np.stack([te, te ** 2 / 2, te ** 3 / 3], axis=1)
    first = e1 <= e2
    faces = np.full((45, 16), -1)
    faces[:, 0] = 0
    faces[:, 1] = np.where(first, 1, 2)

    def rows(a, b, T):
        return np.stack([T[:, 0], a * T[:, 0], b * T[:, 0], T[:, 1], a * a * T[:, 0],
                         b * b * T[:, 0], T[:, 2], a * b * T[:, 0], a * T[:, 1],
                         b * T[:, 1]], axis=1)

    gx, gw = _gauss(16)
    exact = np.zeros(10)
    for bj, wj in zip(b0 + (b1 - b0) * gx, (b1 - b0) * gw):
        grid = np.linspace(a0, a1, 2001)
        f = exit1(grid, np.full_like(grid, bj)) - exit2(grid, np.full_like(grid, bj))
        cuts = [a0]
        for i in np.flatnonzero(np.sign(f[:-1]) != np.sign(f[1:])):
            lo, hi = grid[i], grid[i + 1]
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                fm = exit1(np.array([mid]), np.array([bj]))[0] - exit2(
                    np.array([mid]), np.array([bj]))[0]
                lo, hi = (mid, hi) if np.sign(fm) == np.sign(f[i]) else (lo, mid)
            cuts.append(0.5 * (lo + hi))
        cuts.append(a1)
        for s_, e_ in zip(cuts[:-1], cuts[1:]):
            a = s_ + (e_ - s_) * gx
            b = np.full_like(a, bj)
            t = np.minimum(exit1(a, b), exit2(a, b))
            Te = np.stack([t, t ** 2 / 2, t ** 3 / 3], axis=1)
            exact += wj * ((e_ - s_) * gw) @ rows(a, b, Te)
    return ra, rb, w, T, np.where(first, 10, 20), faces, np.array([cell]), exact, (
        w[:, None] * rows(ra, rb, T))


def _kink_errors(data, pivot_min, kink_conic=True, moments=slice(None), face_planar=None):
    """(kind, own rule's error, children's error) of :func:`_singular_corrections` on
    :func:`_kink_cell`'s data, relative per moment, the largest over ``moments``
    (``face_planar``: which of its faces 0, 1, 2 are planes, None for unknown)."""
    from solidray.massprops import _gauss, _singular_corrections
    ra, rb, w, T, sig, faces, rect, exact, base = data
    co, ck, unc, kind = _singular_corrections(
        ra[None], rb[None], T[None], sig[None].astype(np.int64), np.full((1, 45), 2, np.int64),
        faces[None].astype(np.int64), w[None], rect, 9, *_gauss(8),
        tolerances.MASSPROPS_MODEL_DET_MIN, pivot_min, kink_conic, face_planar=face_planar)
    own = base[:9].sum(axis=0) + co[0]
    kid = base[9:].sum(axis=0) + ck[0]
    rel = lambda v: (np.abs(v - exact) / np.abs(exact))[moments].max()
    return kind[0], rel(own), rel(kid)


def test_kink_model_of_plane_faces_is_exact_for_every_moment():
    """One projected edge between two plane faces: the chord is linear on either side, so
    T1 and T2 are quadratic and cubic there.  With the kink model's fits to those degrees
    the cell's own rule and its children's agree with the exact moments for all ten to
    rounding (2e-15 here; each side holds about half of the 45 rays); with plane fits (what
    the model had before session 15) the second moments' remainder kink stays: 6e-4 and
    4e-5 of them for the cell's own rule and its children's.  Plane fits whose sides'
    curvature nothing pins down are taken only where every face is known to be a plane
    (session 17): without that knowledge the cell is not modelled."""
    data = _kink_cell(lambda a, b: 1.0 + 0.3 * a + 0.2 * b,
                      lambda a, b: 1.26 - 0.4 * a + 0.1 * b)   # edge a = (0.26 - 0.1 b) / 0.7
    kind, own, kid = _kink_errors(data, tolerances.MASSPROPS_MODEL_PIVOT_MIN)
    assert kind == 1 and own < 1e-12 and kid < 1e-12
    planes = np.ones(3, bool)
    kind, own, kid = _kink_errors(data, np.inf, face_planar=planes)     # plane fits only
    assert kind == 1 and own > 1e-4 and kid > 1e-5
    assert _kink_errors(data, np.inf)[0] == 0             # ... on faces not known planar
    assert _kink_errors(data, np.inf, face_planar=np.array([True, True, False]))[0] == 0


def test_kink_model_on_a_curved_edge():
    """A curved face (exit t quadratic in a, b) meets a plane one: their edge projects to
    a conic.  With T0's fits quadratics the kink lies on that conic and the moments of T0
    (volume, first and second plane moments) are exact to rounding (7e-16); with plane
    fits and a line (before session 15) they are off by 7e-4 (the cell's own rule) and
    4e-5 (its children's)."""
    data = _kink_cell(lambda a, b: 1.0 + 0.3 * a + 0.2 * b + 0.8 * a * a + 0.3 * b * b,
                      lambda a, b: 1.36 - 0.4 * a + 0.1 * b)
    t0_moments = [0, 1, 2, 4, 5, 7]
    kind, own, kid = _kink_errors(data, tolerances.MASSPROPS_MODEL_PIVOT_MIN,
                                  moments=t0_moments)
    assert kind == 1 and own < 1e-11 and kid < 1e-11
    kind, own, kid = _kink_errors(data, tolerances.MASSPROPS_MODEL_PIVOT_MIN,
                                  kink_conic=False, moments=t0_moments)
    assert kind == 1 and min(own, kid) > 1e-5


def test_direction_is_generic():
    d = DIRECTION
    assert abs(np.linalg.norm(d) - 1) < 1e-15
    assert np.all(np.abs(d) > 0.2)                     # no axis plane
    assert np.abs(np.abs(d)[:, None] - np.abs(d)[None]).max() > 0.05
    assert len({round(abs(x), 3) for x in d}) == 3     # no 45-degree diagonal plane


def _rotation_taking_z_to(d, spin=0.3):
    """A rotation (3, 3) taking e_z to the unit vector d, turned by ``spin`` about it first."""
    d = np.asarray(d, float) / np.linalg.norm(d)
    c, s = math.cos(spin), math.sin(spin)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    e1 = np.cross([0.0, 1.0, 0.0], d)
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(d, e1), d]) @ Rz


def _box_along(d, size=(30.0, 20.0, 10.0)):
    """A box (raw patches) whose four side faces hold the direction d, with its exact
    volume, centre and inertia (OCCT convention)."""
    from solids import cube
    R = _rotation_taking_z_to(d)
    a = np.array(size)
    P = ((cube() - 0.5) * a) @ R.T + np.array([1.0, 2.0, 3.0])
    V = float(np.prod(a))
    C = R @ np.diag(V * a * a / 12.0) @ R.T
    return P, V, np.array([1.0, 2.0, 3.0]), np.trace(C) * np.eye(3) - C


def test_choose_direction_avoids_walls_along_the_rays():
    """A face that holds the rays' direction is a step in the chord (session 14, a helper's
    hunt: a box whose four faces hold DIRECTION did not converge at 1e-4 in 1M rays, nor
    0.05 degrees off).  Such a solid gets another direction, which no face holds; an
    axis-aligned box, a torus and a box whose faces are 7 degrees off keep DIRECTION."""
    from solids import cube
    from solidray.massprops import DIRECTION_CANDIDATES, choose_direction, edge_on_areas
    c0 = tolerances.MASSPROPS_EDGE_ON_COS
    cand = DIRECTION_CANDIDATES
    assert np.array_equal(cand[0], DIRECTION)
    assert np.allclose(np.linalg.norm(cand, axis=1), 1.0)
    a = np.sort(np.abs(cand[1:]), axis=1)
    assert a[:, 0].min() > 0.17 and np.diff(a, axis=1).min() >= 0.05   # generic, all
    def tilted(deg):
        # DIRECTION turned by deg in the box's diagonal plane (both side normals move)
        t = math.radians(deg)
        return _rotation_taking_z_to(DIRECTION) @ np.array(
            [math.sin(t) / math.sqrt(2.0), math.sin(t) / math.sqrt(2.0), math.cos(t)])

    for tilt in (0.0, 0.05, 3.0):
        P = _box_along(tilted(tilt))[0]
        walls, grazing, area = edge_on_areas(P, cand[:1])
        assert walls[0] > 0.1 * area            # four of six faces, 3 / 5.5 of the area
        got = choose_direction(P)
        assert not np.array_equal(got, DIRECTION)
        normals = np.cross(P[:, 3, 0] - P[:, 0, 0], P[:, 0, 3] - P[:, 0, 0])
        normals /= np.linalg.norm(normals, axis=1)[:, None]
        assert np.abs(normals @ got).min() > c0, tilt
    # 10 degrees in the diagonal plane: the side faces 7.1 degrees off the rays
    assert np.array_equal(choose_direction(_box_along(tilted(10.0))[0]), DIRECTION)
    assert np.array_equal(choose_direction(cube()), DIRECTION)
    assert np.array_equal(choose_direction(torus()), DIRECTION)


def test_box_with_walls_along_direction_converges():
    """The box of the test above at 1e-4: it took 1.02M rays along DIRECTION and stopped
    unconverged (volume 1.1x, inertia 2.6x the tolerance); along its own direction it
    converges, the estimate bounds the exact error, and the direction is reported."""
    P, V, c, I = _box_along(DIRECTION)
    mp = mass_properties(P, 1e-4)
    t = mp.solids[0]
    assert t.converged and t.rays < 200_000, t.rays
    assert not np.allclose(t.direction, DIRECTION, rtol=0, atol=1e-3)
    assert np.array_equal(mp.direction, t.direction)
    assert mp.as_dict()["solids"][0]["direction"] == [float(x) for x in t.direction]
    err, est, rel = check_against(mp.total, V, c, I, float(np.linalg.norm([30, 20, 10])))
    for k in err:
        assert err[k] <= est[k], (k, err[k], est[k])
    # the same along DIRECTION when asked for, to the budget
    forced = mass_properties(P, 1e-4, max_rays=150_000, direction=2.0 * DIRECTION)
    assert np.allclose(forced.solids[0].direction, DIRECTION, rtol=0, atol=1e-15)
    assert not forced.solids[0].converged


def test_solids_with_their_own_directions():
    """Two solids, one with walls along DIRECTION: each is cast along its own direction,
    and the document's direction, which they do not share, is null."""
    from solids import cube
    from solidray.patchset import PatchSet
    P, V, c, I = _box_along(DIRECTION)
    both = np.concatenate([P, cube(lo=(100.0, 0.0, 0.0), size=10.0)])
    ps = PatchSet.from_patches(both, solid=np.repeat([0, 1], 6))
    mp = mass_properties(ps, 1e-3)
    a, b = mp.solids
    # (the directions as the rays run, normalized: to the last bit)
    assert np.allclose(b.direction, DIRECTION, rtol=0, atol=1e-15)
    assert not np.allclose(a.direction, DIRECTION, rtol=0, atol=1e-3)
    assert mp.direction is None
    doc = mp.as_dict()
    assert doc["direction"] is None and doc["total"]["direction"] is None
    assert doc["solids"][1]["direction"] == [float(x) for x in b.direction]
    assert abs(b.volume - 1000.0) <= b.error_estimate["volume"]
    assert abs(a.volume - V) <= a.error_estimate["volume"]


@pytest.mark.parametrize("bad", [(0, 0, 0), (1, 2), (1, np.nan, 0), (np.inf, 0, 1), "up",
                                 [[1, 2, 3]]])
def test_direction_argument_checked(bad):
    from solids import cube
    with pytest.raises(ValueError, match="direction"):
        mass_properties(cube(), 1e-2, direction=bad)


def test_direction_along_the_projection_hint():
    """A direction given along the hint ray_frame projects for its first axis (a review's
    finding, session 14: the frame came out of rounding noise and the cube was refused as
    inconsistent) gets the second hint: an orthonormal frame, and the right volume."""
    from solids import cube
    from solidray.massprops import _AXIS_HINT
    for d in (_AXIS_HINT, _AXIS_HINT + 1e-9):
        fr = ray_frame(cube(), d)
        np.testing.assert_allclose(fr.axes @ fr.axes.T, np.eye(3), atol=1e-15)
        mp = mass_properties(cube(), 1e-4, direction=d)
        assert abs(mp.total.volume - 1.0) <= mp.total.error_estimate["volume"]


def test_direction_argument_normalized():
    from solidray.massprops import _check_direction
    assert np.allclose(_check_direction((1e308, 1e308, 1e308)), 3 ** -0.5, rtol=1e-15)
    assert np.allclose(_check_direction((5e-324, 0, 0)), (1, 0, 0))
    d = (0.3, -0.2, 0.9)
    assert np.allclose(_check_direction(d), np.array(d) / np.linalg.norm(d), rtol=1e-15)


@pytest.mark.parametrize("size", [(1.0, 1.0, 1.0), (100.0, 60.0, 0.01), (0.5, 40.0, 3.0)])
def test_max_chord_bounds_every_ray_through_the_box(size):
    from solids import cube
    P = cube() * np.array(size)
    frame = ray_frame(P)
    # chords through the box of rays over the whole plane, by slabs (independent of it)
    rng = np.random.default_rng(3)
    a = rng.uniform(frame.lo[0], frame.hi[0], 200_000)
    b = rng.uniform(frame.lo[1], frame.hi[1], 200_000)
    o, d = frame.origins(a, b), frame.axes[2]
    t0 = (np.zeros(3) - o) / d
    t1 = (np.array(size) - o) / d
    chord = np.clip(np.minimum(t0, t1).max(axis=1) * -1 + np.maximum(t0, t1).min(axis=1),
                    0.0, None)
    # (the slabs' t are ~|t_start| large: their difference carries that much round-off)
    slack = 8 * np.finfo(float).eps * (abs(frame.t_start) + frame.t_hi - frame.t_lo)
    assert chord.max() <= frame.max_chord + slack
    assert frame.max_chord <= frame.t_hi - frame.t_lo
    assert chord.max() >= 0.99 * frame.max_chord        # and it is the box's longest
    if size[2] == 0.01:   # a thin plate: its thickness over the ray's cosine
        assert frame.max_chord == pytest.approx(0.01 / abs(d[2]), rel=1e-12)
        assert frame.t_hi - frame.t_lo > 1000 * frame.max_chord


# ---------------------------------------------------------------------------------------
# Raw patch solids against the divergence theorem


@pytest.fixture(scope="module")
def cube_run():
    P = bulged_cube(0.25)
    return P, mass_properties(P, 1e-3)


def test_divergence_theorem_bulged_cube(cube_run):
    P, mp = cube_run
    V, c, I = central(*divergence_moments(P))
    assert abs(V - bulged_cube_volume(0.25)) < 1e-12   # the closed form in tests/solids.py
    diag = math.sqrt(3) * 1.5
    err, est, rel = check_against(mp.total, V, c, I, diag)
    for k in err:
        assert err[k] <= est[k], (k, err[k], est[k])
    assert rel["volume"] <= 1e-3 and rel["center_of_mass"] <= 1e-3 and rel["inertia"] <= 1e-2
    assert mp.total.inconsistent_rays == 0
    assert mp.total.rays > 0 and mp.total.patches == 6


def test_divergence_theorem_torus_translated():
    # Hermite torus, moved off the origin and rotated: all ten moments non-trivial
    P = torus(2.0, 0.75, 12, 8)
    th = 0.3
    Rm = np.array([[1, 0, 0], [0, math.cos(th), -math.sin(th)], [0, math.sin(th), math.cos(th)]])
    P = P @ Rm.T + np.array([10.0, -4.0, 2.5])
    V, c, I = central(*divergence_moments(P))
    mp = mass_properties(P, 1e-2, density=2.0)
    p = mp.total
    lo = P.reshape(-1, 3).min(0)
    hi = P.reshape(-1, 3).max(0)
    diag = float(np.linalg.norm(hi - lo))
    assert abs(p.mass - 2.0 * p.volume) < 1e-12 * p.mass
    err = {"volume": abs(p.volume - V), "center_of_mass": float(np.linalg.norm(p.center_of_mass - c)),
           "inertia": float(np.linalg.norm(p.inertia - 2.0 * I))}
    for k in err:
        assert err[k] <= p.error_estimate[k], (k, err[k], p.error_estimate[k])
    assert err["volume"] <= 1e-2 * V
    assert err["center_of_mass"] <= 1e-2 * diag


def test_deterministic_across_threads(cube_run):
    P, _ = cube_run
    a = mass_properties(P, 1e-2, threads=1)
    b = mass_properties(P, 1e-2, threads=2)
    assert a.total.volume == b.total.volume
    assert np.array_equal(a.total.inertia, b.total.inertia)
    assert np.array_equal(a.total.center_of_mass, b.total.center_of_mass)
    assert a.total.rays == b.total.rays


def test_kink_and_fold_corrections_split_over_threads_keep_the_bits(monkeypatch):
    """The cells' kink and fold corrections run in blocks on the threads: with every
    block a few cells (the split forced), 1, 2 and 3 threads give the same bits."""
    import solidray.massprops as mpm
    model = load_step(MODELS / "cylinder.step")
    ref = mass_properties(model, 1e-3, threads=1).total
    monkeypatch.setattr(mpm, "_CORRECT_BLOCK_MIN", 1)
    for t in (2, 3):
        r = mass_properties(model, 1e-3, threads=t).total
        assert r.rays == ref.rays
        assert r.volume == ref.volume
        assert np.array_equal(r.inertia, ref.inertia)
        assert np.array_equal(r.error_estimate["inertia"], ref.error_estimate["inertia"])


def test_deterministic_across_threads_on_a_step_part():
    """Rounds cut into one block per thread and rounds cut into fixed blocks give the same
    bits on 1, 2 and 3 threads (casts too small to cut: the cube test above)."""
    import re

    from solidray.massprops import _SPLIT_MIN
    model = load_step(MODELS / "cylinder.step")
    seen = []
    runs = [mass_properties(model, 1e-4, threads=t, progress=lambda f, m: seen.append(m)).total
            for t in (1, 2, 3)]
    rays = [int(m.group(1)) for s in seen[:len(seen) // 3] if (m := re.search(r"(\d+) rays", s))]
    cast = np.diff([0] + rays)
    block = tolerances.MASSPROPS_CAST_BLOCK
    assert ((cast >= 2 * _SPLIT_MIN) & (cast <= block)).any() and (cast > block).any()
    for r in runs[1:]:
        assert r.rays == runs[0].rays > 2 * tolerances.MASSPROPS_CAST_BLOCK
        assert r.volume == runs[0].volume
        assert np.array_equal(r.inertia, runs[0].inertia)
        assert np.array_equal(r.center_of_mass, runs[0].center_of_mass)


def test_fit_tolerance_follows_the_mass_tolerance():
    """A path is imported at the fit tolerance the mass tolerance asks for: at 1e-6 the
    cylinder's fit term is a small share of the inertia budget (at the fixed 1e-7 fit it
    was 0.99 of it, leaving the quadrature only its floor share)."""
    assert tolerances.fit_tolerance_rel(1e-6) == pytest.approx(1e-8)
    assert tolerances.fit_tolerance_rel(1e-20) == tolerances.FIT_TOLERANCE_MIN_REL
    assert tolerances.fit_tolerance_rel(1.0) == tolerances.FIT_TOLERANCE_MAX_REL
    path = MODELS / "cylinder.step"
    coarse = load_step(path)
    mp = mass_properties(path, 1e-6, max_rays=20_000)
    fit = mp.total.error_estimate["terms"]["fit"]
    imax = float(np.max(mp.total.principal_moments))
    assert mp.total.patches > len(coarse.patches)
    assert fit["inertia"] <= 0.25 * 1e-6 * imax
    assert fit["volume"] <= 0.05 * 1e-6 * mp.total.volume
    old = mass_properties(coarse, 1e-6, max_rays=20_000).total.error_estimate["terms"]["fit"]
    assert old["inertia"] > 0.5 * 1e-6 * imax
    # stopped by the budget: not converged, and the warning says by how much and what to do
    assert not mp.total.converged
    (w,) = [w for w in mp.warnings if "ray budget" in w]
    ee, V = mp.total.error_estimate, mp.total.volume
    assert f"volume {ee['volume'] / (1e-6 * V):.0f}x" in w and "max_rays 20000" in w
    assert "--max-rays" in w


@pytest.mark.parametrize("which", ["cube", "tetrahedron"])
def test_raw_patches_are_faces_of_their_own(which):
    # (a helper's fuzzing, session 20) a raw patch set puts every patch under face -1, and
    # the quadrature, which tells structure by the faces a cell's rays cross, saw none
    # across the solid's edges: the unit cube 8.4e-6 off at tolerance 1e-6 on an estimate
    # of 1.9e-7, "converged", at every tolerance from 1e-4 down; the tetrahedron 2.0e-6 on
    # 1.1e-6
    from solids import cube, tetrahedron
    if which == "cube":
        P, V, c = cube(), 1.0, np.full(3, 0.5)
    else:
        P = tetrahedron([0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1])
        V, c = 1.0 / 6.0, np.full(3, 0.25)
    for tol in (1e-4, 1e-6):
        r = mass_properties(P, tol).total
        ee = r.error_estimate
        assert abs(r.volume - V) <= min(ee["volume"], tol * V)
        assert np.linalg.norm(r.center_of_mass - c) <= ee["center_of_mass"]
    # as a PatchSet whose faces are numbered, the same bits
    from solidray.patchset import PatchSet
    n = len(P)
    ps = PatchSet(P, np.zeros(n, np.int64), np.arange(n), np.ones(n, np.int8),
                  np.tile([0.0, 1.0, 0.0, 1.0], (n, 1)))
    assert mass_properties(ps, 1e-6).total.volume == r.volume


def test_raw_patches_gather_into_faces_along_smooth_edges():
    # a smooth surface is one face (each patch a face of its own made every patch
    # boundary of the raw NURBS sphere structure: 1M rays at 1e-4, not converged); a
    # cube's creases part its six
    from solids import cube, torus
    from solidray.massprops import _own_faces
    from solidray.patchset import PatchSet
    assert sorted(_own_faces(PatchSet.from_patches(cube())).face) == [0, 1, 2, 3, 4, 5]
    assert set(_own_faces(PatchSet.from_patches(torus())).face) == {0}
    # given faces stay, the raw patches numbered after them
    ps = PatchSet.concatenate([PatchSet(cube(), np.zeros(6, np.int64), np.full(6, 3),
                                        np.ones(6, np.int8), np.tile([0.0, 1, 0, 1], (6, 1))),
                               PatchSet.from_patches(cube(lo=(5, 0, 0)))])
    assert list(_own_faces(ps).face) == [3] * 6 + [4, 5, 6, 7, 8, 9]


def test_budget_warning_with_estimates_within_the_tolerance():
    # (a helper's STEP sweep: a Fusion 360 body stopped at the budget with every estimate
    # below the tolerance, its forced splits unfinished, and the warning said its estimate
    # had not met the tolerance, with no factor)
    from solidray.massprops import _budget_warning
    w = _budget_warning("body", 1_001_737, 1_000_000, {})
    assert "within the tolerance" in w and "before its error estimate met" not in w
    assert "max_rays 1000000" in w and "--max-rays" in w
    w = _budget_warning("body", 10, 5, {"volume": 3.4, "inertia": 12.0})
    assert "volume 3.4x, inertia 12x the tolerance" in w


def test_volume_only_is_cheaper(cube_run):
    P, _ = cube_run
    full = mass_properties(P, 1e-3)
    vol = mass_properties(P, 1e-3, volume_only=True)
    assert vol.total.rays <= full.total.rays
    assert abs(vol.total.volume - bulged_cube_volume(0.25)) <= vol.total.error_estimate["volume"]


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_options(bad, cube_run):
    P, _ = cube_run
    with pytest.raises(ValueError):
        mass_properties(P, tolerance=bad)
    with pytest.raises(ValueError):
        mass_properties(P, density=bad)


def _unit_cube():
    from solids import cube
    return cube()


@pytest.mark.parametrize("case, reason", [
    ("open", "count does not return to zero"),      # a face missing: rays end inside
    ("inverted", "count exceeds one"),              # a face turned inside out
])
def test_not_a_solid_is_refused(case, reason):
    P = _unit_cube()
    P = P[:-1] if case == "open" else np.concatenate([flip(P[:1]), P[1:]])
    with pytest.raises(InconsistentSolidError) as exc:
        mass_properties(P, 1e-4)
    e = exc.value
    assert isinstance(e, ValueError) and "\n" not in str(e)
    assert reason in str(e) and e.reasons[reason] > 0
    # refused once past the limit, not after chasing the bad rays to the ray budget
    assert tolerances.MASSPROPS_INCONSISTENT_MIN < e.inconsistent <= e.rays
    assert e.inconsistent > tolerances.MASSPROPS_INCONSISTENT_SHARE * e.rays
    assert e.rays < 20_000
    # the same patches, closed and outward: a volume, no inconsistent ray
    p = mass_properties(_unit_cube(), 1e-4)
    assert p.total.inconsistent_rays == 0 and abs(p.total.volume - 1.0) < 1e-4


@pytest.mark.parametrize("scale, words", [(1e40, "across"), (1e-40, "across"),
                                          (1e80, "across")])
def test_absurd_scales_are_refused(scale, words):
    # its moments would overflow float64 (1e40: an inf inertia estimate before the check;
    # 1e-260: a volume of 0) or, past 2**240, the crossings' normals (no span, silently)
    with pytest.raises(ValueError, match=words):
        mass_properties(bulged_cube() * scale, 1e-3)


@pytest.mark.parametrize("scale", [1e-20, 1e20])
def test_scaled_solid_is_the_same_solid(scale):
    ref = mass_properties(bulged_cube(), 1e-3, max_rays=60_000)
    got = mass_properties(bulged_cube() * scale, 1e-3, max_rays=60_000)
    # (the same rays; the values agree to far within the estimate, not bit for bit: a
    # model's acceptance test can flip on round-off; before Newton's t-step was scaled, at
    # 1e6 3864 of the 60k rays were inconsistent and the volume 1.5e-4 off)
    assert got.total.rays == ref.total.rays and got.total.inconsistent_rays == 0
    assert got.total.volume / scale ** 3 == pytest.approx(ref.total.volume, rel=1e-7)
    assert abs(got.total.volume / scale ** 3 - bulged_cube_volume(0.25)) <= (
        got.total.error_estimate["volume"] / scale ** 3)


def test_a_shell_without_volume_is_refused():
    # Two coincident squares facing away from each other close a shell with no inside
    # (a helper's STEP hunt: such a file ran to the ray budget, 116 s, then divided by
    # its zero volume)
    g = np.linspace(0.0, 1.0, 4)
    sq = np.stack(list(np.meshgrid(g, g, indexing="ij")) + [np.zeros((4, 4))], axis=-1)
    with pytest.raises(EmptySolidError, match="find no volume inside it"):
        mass_properties(np.stack([sq, flip(sq[None])[0]]), 1e-4)


def test_coarse_fit_is_charged_not_refused():
    # A fit 1000x coarser than solidray's own (1e-4 of the part) opens gaps at the
    # cylinder's rims that rays slip through: thin bands of inconsistent rays, charged
    # their chord and warned about.  (Counted alone they made this valid solid refused.)
    m = load_step(MODELS / "cylinder.step", relative_tolerance=1e-4)
    p = mass_properties(m, 1e-3, max_rays=100_000)
    s = p.solids[0]
    assert s.inconsistent_rays > tolerances.MASSPROPS_INCONSISTENT_MIN
    assert any("stayed inconsistent" in w and "fitted coarsely (0.0001 of its size" in w
               for w in p.warnings)
    assert abs(s.volume - math.pi * 100 * 30) <= s.error_estimate["volume"]
    assert s.error_estimate["terms"]["inconsistent"]["volume"] > 0


def _sewn_box_with_a_gap(path, lift):
    """A 10 mm box whose top face is lifted by ``lift`` and sewn back at 1e-2 mm (OCCT's
    BRepCheck calls it valid: its edge tolerances cover the gap), written to ``path``;
    returns OCCT's volume of it."""
    import cadquery as cq
    from OCP.BRepBuilderAPI import (BRepBuilderAPI_MakeSolid, BRepBuilderAPI_Sewing,
                                    BRepBuilderAPI_Transform)
    from OCP.BRepLib import BRepLib
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.TopAbs import TopAbs_SHELL
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from OCP.gp import gp_Trsf, gp_Vec
    sew = BRepBuilderAPI_Sewing(1e-2)
    for f in cq.Shape.cast(BRepPrimAPI_MakeBox(10, 10, 10).Shape()).Faces():
        if abs(f.Center().z - 10) < 1e-9:
            t = gp_Trsf()
            t.SetTranslation(gp_Vec(0, 0, lift))
            f = cq.Shape.cast(BRepBuilderAPI_Transform(f.wrapped, t, True).Shape())
        sew.Add(f.wrapped)
    sew.Perform()
    shell = TopExp_Explorer(sew.SewedShape(), TopAbs_SHELL).Current()
    solid = BRepBuilderAPI_MakeSolid(TopoDS.Shell_s(shell)).Solid()
    BRepLib.OrientClosedSolid_s(solid)
    cq.exporters.export(cq.Workplane().add(cq.Shape.cast(solid)), str(path))
    return cq.importers.importStep(str(path)).val().Volume()


def test_gaps_between_sewn_faces_are_charged(tmp_path):
    # Found by a helper's STEP hunt: the volume of a model whose faces miss their edges by
    # 3e-3 mm is only defined to ~area x gap; the estimate ignored it and missed OCCT by
    # 9x (top lifted; 37x lowered), with no warning.  Now each face is charged its area x
    # its edges' measured distance from it (the 'gaps' term), and the import warns.
    for lift in (3e-3, -3e-3):
        path = tmp_path / f"gap_box_{lift:+g}.step"
        ref = _sewn_box_with_a_gap(path, lift)
        m = load_step(path)
        assert max(f.edge_gap for f in m.faces) == pytest.approx(abs(lift) / 2, rel=0.05)
        assert any("off their shared edges" in w for w in m.warnings)
        p = mass_properties(path, 1e-4, max_rays=150_000)
        s = p.solids[0]
        gaps = s.error_estimate["terms"]["gaps"]["volume"]
        assert gaps >= 0.5 * 100 * abs(lift)      # at least the top face's area x its gap
        assert abs(s.volume - ref) <= s.error_estimate["volume"]
        assert any("own gaps at its edges" in w for w in p.warnings)


def test_gaps_between_a_loops_edges_are_charged(tmp_path):
    # A Siemens NX 9 prism (session 21's sweep) has one vertex 4.4e-6 mm off the lines
    # its edges run along: OCCT's face integrals came out 1.5e-7 of the volume off the
    # exact prism, above solidray's estimate (solidray itself was 5.6e-9 off), because
    # the gap between the loop's consecutive edges was only warned about.  The solid is
    # only defined to it: each face is now charged its area x its loops' largest gap
    # (Face.loop_gap) with the edge gaps.  A 10 mm cube's corner moved by 1e-4 mm along
    # its diagonal: the three faces at it have loop gaps of sqrt(2) 1e-4
    import cadquery as cq
    box = tmp_path / "box.step"
    cq.exporters.export(cq.Workplane().box(10, 10, 10), str(box))
    text = box.read_text()
    corner = re.search(r"#(\d+) = VERTEX_POINT\('',#(\d+)\);", text).group(2)
    old = re.search(rf"#{corner} = CARTESIAN_POINT\('',\(([^)]*)\)\);", text)
    moved = [float(x) + 1e-4 for x in old.group(1).split(",")]
    path = tmp_path / "box_off_corner.step"
    path.write_text(text.replace(old.group(0), f"#{corner} = CARTESIAN_POINT('',("
                                 + ",".join(repr(x) for x in moved) + "));"))
    m = load_step(path)
    gaps = sorted(f.loop_gap for f in m.faces)
    assert gaps[:3] == [0.0] * 3
    assert gaps[3:] == pytest.approx([2 ** 0.5 * 1e-4] * 3, rel=1e-6)
    assert any("trim loops with gaps between edges" in w for w in m.warnings)
    s = mass_properties(m, 1e-6).solids[0]
    charged = s.error_estimate["terms"]["gaps"]["volume"]
    assert charged >= 0.99 * 3 * 100 * 2 ** 0.5 * 1e-4
    assert abs(s.volume - 1000.0) <= s.error_estimate["volume"]


def test_faceted_box_with_a_face_repaired_by_the_reader():
    # tests/data/faceted_box_oneflip.step (a helper's hand-written FACETED_BREP, one
    # face's loop the wrong way round; OCCT's reader repairs it, giving one edge a
    # tolerance as long as the edge and a pcurve running against it).  Measured at equal
    # parameters that edge looked 6 mm off its face, which widened every edge band to
    # 6 mm and merged the box's crossings into nothing
    m = load_step(Path(__file__).parent / "data" / "faceted_box_oneflip.step")
    assert max(f.edge_gap for f in m.faces) < 1e-9
    p = mass_properties(m, 1e-4)
    assert abs(p.total.volume - 240.0) <= p.total.error_estimate["volume"]


@pytest.mark.parametrize("shift, overlap", [(0.5, 0.5), (1.0, 0.0), (3.0, 0.0)])
def test_overlapping_solids_are_flagged(shift, overlap):
    # Two unit cubes, shifted along x by 0.5 (half of each is common: the total counts it
    # twice), by 1 (touching: nothing common) and by 3 (apart)
    from solidray.patchset import PatchSet
    from solids import cube
    cp = np.concatenate([cube(), cube(lo=(shift, 0.0, 0.0))])
    ps = PatchSet(cp, np.repeat([0, 1], 6), np.full(12, -1), np.ones(12, np.int8),
                  np.tile([0.0, 1.0, 0.0, 1.0], (12, 1)))
    p = mass_properties(ps, 1e-4)
    flagged = [w for w in p.warnings if "overlap" in w]
    if overlap:
        (w,) = flagged
        common = float(w.split("about ")[1].split(" ")[0])
        assert abs(common - overlap) < 0.05 * overlap
        assert abs(p.total.volume - 2.0) <= p.total.error_estimate["volume"]   # summed
    else:
        assert flagged == []


def test_small_parts_far_apart_in_an_assembly(tmp_path):
    # Two 10 mm cylinders 5000 mm apart.  When the fit tolerance was relative to the
    # assembly (5010 mm), each cylinder's side was fitted to 5e-4 mm at 1e-4 (3e-5 of its
    # own size): its caps' trim band then reached past the fitted side, rays there crossed
    # a cap and nothing else, and the valid solid was refused as inconsistent
    from solids import write_far_pair
    path = write_far_pair(tmp_path / "far_pair.step")
    mp = mass_properties(str(path), 1e-4)
    exact = math.pi * 25 * 10
    for s, x in zip(mp.solids, (0.0, 5000.0)):
        assert s.inconsistent_rays == 0
        assert abs(s.volume - exact) <= s.error_estimate["volume"] <= 1e-4 * exact
        assert abs(s.center_of_mass[0] - x) <= s.error_estimate["center_of_mass"]
    # the same part twice: the same rays in its own frame, the same volume
    assert mp.solids[0].rays == mp.solids[1].rays
    assert mp.solids[0].volume == pytest.approx(mp.solids[1].volume, rel=1e-12)


@pytest.mark.parametrize("scale, offset", [(0.1, 1e6), (1.0, 1e7)])
def test_solid_far_from_the_origin_is_the_same_solid(scale, offset):
    # Far out, round-off alone leaves Newton a residual of a few ulps of the coordinates
    # (~1e-9 at 1e7), above 1e-10 of a 0.1-wide patch: before the residual test allowed
    # for it (tolerances.NEWTON_ROUNDOFF) every root there counted as unconverged, and
    # both cubes were refused as inconsistent (~150 of 14k rays)
    ref = mass_properties(bulged_cube() * scale, 1e-3, max_rays=60_000)
    got = mass_properties(bulged_cube() * scale + offset, 1e-3, max_rays=60_000)
    assert got.total.inconsistent_rays == 0
    assert got.total.rays == pytest.approx(ref.total.rays, rel=0.01)
    assert abs(got.total.volume - bulged_cube_volume(0.25) * scale ** 3) <= (
        got.total.error_estimate["volume"])
    assert np.all(np.abs(got.total.center_of_mass - ref.total.center_of_mass - offset)
                  <= got.total.error_estimate["center_of_mass"] + 1e-15 * offset)


def test_revolution_against_greens_theorem(tmp_path):
    # A 270-degree revolution of a B-spline profile, against its exact moments (Green's
    # theorem along the spline, tests/reference.py).  OCCT's own inertia is off by ~1e-6
    # here (bench/sweep.py at 1e-6 showed solidray 9.6e-7 "off" OCCT, over its estimate;
    # against the exact value it is 6.3e-8, the estimate 9.0e-7)
    import cadquery as cq
    from OCP.BRepAdaptor import BRepAdaptor_Curve
    from OCP.gp import gp_Pnt, gp_Vec
    from reference import revolution_moments
    prof = (cq.Workplane("XZ").spline([(2, 0), (6, 5), (4, 12), (7, 18)],
                                      includeCurrent=False)
            .lineTo(0, 18).lineTo(0, 0).close())
    path = tmp_path / "revolve_270.step"
    cq.exporters.export(prof.revolve(270, (0, 0, 0), (0, 1, 0)), str(path))
    (edge,) = [e for e in prof.val().Edges() if e.geomType() == "BSPLINE"]
    curve = BRepAdaptor_Curve(edge.wrapped)
    knots = [curve.BSpline().Knot(i) for i in range(1, curve.BSpline().NbKnots() + 1)]
    gx, gw = np.polynomial.legendre.leggauss(20)
    rows = []
    for a, b in zip(knots[:-1], knots[1:]):
        for x, w in zip(gx, gw):
            p, v = gp_Pnt(), gp_Vec()
            curve.D1(0.5 * (a + b) + 0.5 * (b - a) * x, p, v)
            assert abs(p.Y()) < 1e-12                     # the profile is in y = 0
            rows.append((p.X(), p.Z(), v.Z(), 0.5 * (b - a) * w))
    r, z, dz, w = np.array(rows).T
    # turned about +z from the profile's plane (theta 0 at +x) by 270 degrees
    V, m1, m2 = revolution_moments(r, z, dz, w, 0.0, 1.5 * np.pi)
    c = m1 / V
    I = (np.trace(m2) * np.eye(3) - m2) - V * (c @ c * np.eye(3) - np.outer(c, c))
    p = mass_properties(path, 1e-4).total
    ee = p.error_estimate
    lmax = np.abs(np.linalg.eigvalsh(I)).max()
    diag = load_step(path).length_scale
    errs = (abs(p.volume - V), np.linalg.norm(p.center_of_mass - c),
            np.linalg.norm(p.inertia - I))
    assert errs[0] <= ee["volume"] and errs[0] <= 1e-4 * V
    assert errs[1] <= ee["center_of_mass"] and errs[1] <= 1e-4 * diag
    assert errs[2] <= ee["inertia"] and errs[2] <= 1e-3 * lmax


def test_self_intersecting_step_is_refused():
    # OCCT's BRepCheck passes this sweep; its rays' crossing counts go negative
    with pytest.raises(InconsistentSolidError, match="count goes negative"):
        mass_properties(MODELS / "bad" / "self_intersecting.step", 1e-3)


# ---------------------------------------------------------------------------------------
# STEP models against OCCT


def occt_ref(name, solid=None):
    m = REF["models"][name]
    r = m["total"]["occt"] if solid is None else m["solids"][solid]["occt"]
    return r["volume"], np.array(r["centre_of_mass"]), np.array(r["inertia_com"])



def x_flux_moments(P, n=10):
    """(V, (3,), (3, 3)) of a closed outward patch set from fields along x only:
    ``int x^a y^b z^c dV`` is the flux of ``(x^(a+1) y^b z^c / (a + 1), 0, 0)``.  Patches
    with ``n_x = 0`` (planes of constant x-free normal, even untrimmed ones larger than
    their face) contribute exactly 0.  Degree <= 14 per variable: n = 10 is exact."""
    S, Su, Sv, W = gauss_grid(P, n)
    nx = np.cross(Su, Sv)[..., 0] * W
    X, Y, Z = S[..., 0], S[..., 1], S[..., 2]

    def flux(f):
        return float((f * nx).sum())

    V = flux(X)
    m1 = np.array([flux(X * X / 2), flux(X * Y), flux(X * Z)])
    m2 = np.array([[flux(X ** 3 / 3), flux(X * X * Y / 2), flux(X * X * Z / 2)],
                   [0.0, flux(X * Y * Y), flux(X * Y * Z)],
                   [0.0, 0.0, flux(X * Z * Z)]])
    m2 = np.triu(m2) + np.triu(m2, 1).T
    return V, m1, m2


def test_loft_reference_is_the_x_flux_of_its_patches():
    """The loft's reference (models/make_models.py DIVERGENCE: the divergence theorem on
    OCCT's exact faces, where OCCT's own volume integrators are off by 3e-5 of the inertia)
    against the same fluxes on the imported bicubic patches, written here: its caps are
    planes z = const, which carry no x-flux, so the side patches alone give every moment."""
    model = load_step(MODELS / "loft.step")
    P = model.patches.control_points.copy()
    for f in model.faces:
        if f.reversed:
            P[f.patch_slice] = flip(P[f.patch_slice])
    V, c, I = central(*x_flux_moments(P))
    V0, c0, I0 = occt_ref("loft")
    lmax = np.linalg.eigvalsh(I0).max()
    assert abs(V - V0) <= 1e-12 * V0
    assert np.linalg.norm(c - c0) <= 1e-12 * model.length_scale
    assert np.linalg.norm(I - I0) <= 1e-10 * lmax

# Coarse tolerance, cheap models: the estimate must bound the actual error, and the error
# must meet the tolerance in the same relative forms the default-tolerance test uses.
COARSE = ["sphere", "cylinder", "box_with_holes", "assembly_two", "far_from_origin"]


@pytest.mark.parametrize("name", COARSE)
def test_model_coarse_against_occt(name):
    model = load_step(MODELS / REF["models"][name]["file"])
    mp = mass_properties(model, 1e-2)
    V, c, I = occt_ref(name)
    err, est, rel = check_against(mp.total, V, c, I, model.length_scale)
    for k in err:
        assert err[k] <= est[k], (name, k, err[k], est[k])
    assert rel["volume"] <= 1e-2 and rel["center_of_mass"] <= 1e-2 and rel["inertia"] <= 1e-1
    if len(model.solids) > 1:
        for i, s in enumerate(mp.solids):
            Vs, cs, Is = occt_ref(name, i)
            e2, est2, _ = check_against(s, Vs, cs, Is, model.length_scale)
            for k in e2:
                assert e2[k] <= est2[k], (name, i, k)


@pytest.mark.parametrize("name", ["cylinder", "box_with_holes", "loft"])
def test_coarse_tolerance_casts_only_what_it_needs(name):
    """At 0.1 the structure splits down to 2**-MASSPROPS_STRUCTURE_LEVELS of the plane are
    left out (a cell that could not hold the tolerance's worth of volume need not be cut
    up): the first round's ~3.2k rays do (they cast ~22k before, as many as 1e-2), and the
    estimate still bounds the error against OCCT."""
    model = load_step(MODELS / REF["models"][name]["file"])
    mp = mass_properties(model, 1e-1)
    coarse = mass_properties(model, 1e-2)
    assert mp.total.rays < 6000 < coarse.total.rays
    V, c, I = occt_ref(name)
    err, est, rel = check_against(mp.total, V, c, I, model.length_scale)
    for k in err:
        assert err[k] <= est[k], (name, k, err[k], est[k])
    assert rel["volume"] <= 1e-1 and rel["center_of_mass"] <= 1e-1


def _cube_with_feature_along_the_rays(tmp_path, kind):
    """A 100 mm cube with a feature along massprops.DIRECTION (a helper's hunt, session 13)
    and its exact volume: a through hole of radius 0.5 (its ends in the z faces), a sealed
    cylinder void of radius 1 and length 60, or a 60 x 40 x 0.05 slab void whose plane
    holds the direction."""
    import cadquery as cq
    from solidray.massprops import DIRECTION as D
    box = cq.Workplane().box(100, 100, 100)
    if kind == "hole":
        r, off = 0.5, np.array([3.3, -7.7, 0.0])
        cyl = cq.Solid.makeCylinder(r, 400, cq.Vector(*(off - 200 * D)), cq.Vector(*D))
        # (the oblique cylinder between the planes z = +-50: area pi r^2 / D_z, height 100)
        V = 1e6 - math.pi * r * r * 100 / D[2]
    elif kind in ("void", "centred void"):
        r, c = 1.0, np.array([5.0, 4.0, -3.0] if kind == "void" else [0.0, 0.0, 0.0])
        cyl = cq.Solid.makeCylinder(r, 60, cq.Vector(*(c - 30 * D)), cq.Vector(*D))
        V = 1e6 - math.pi * r * r * 60
    else:
        n = np.cross(D, [0.0, 0.0, 1.0])
        n /= np.linalg.norm(n)
        plane = cq.Plane(origin=(2, 3, 1), xDir=tuple(D), normal=tuple(n))
        cyl = cq.Workplane(plane).box(60, 40, 0.05).val()
        V = 1e6 - 60 * 40 * 0.05
    path = tmp_path / f"{kind}.step"
    cq.exporters.export(box.cut(cq.Workplane().add(cyl)).val(), str(path))
    return path, V


@pytest.mark.parametrize("kind", ["hole", "void", "sheet", "centred void"])
def test_feature_between_the_rays_is_seen(tmp_path, kind):
    """Regression (session 13): a feature that no ray of the quadtree crosses left no trace
    in its rules, estimates or structure tests: a 0.5 mm hole, a sealed 1 mm void and a
    0.05 mm slab void, each along the rays in a 100 mm cube, came out as the plain cube,
    "converged", estimates 49x, 109x and 69x below the error at 1e-4 (2700x for the void
    at 1e-6).  Probes cast beside every edge's projection (massprops.edge_probes) now see
    them: the estimate bounds the error.  The void centred in the cube is straddled by the
    rays, so its wall (along the rays) is a step in the chord where its cells' groups do
    not meet: at the kink-and-fold factor its estimate was 0.94 of the error, at the
    step's (tolerances.MASSPROPS_STEP_ERROR_FACTOR) 1.6x it."""
    path, V = _cube_with_feature_along_the_rays(tmp_path, kind)
    # (along DIRECTION, which the feature holds: choose_direction would turn away from it)
    mp = mass_properties(path, 1e-4, direction=DIRECTION)
    assert abs(mp.total.volume - V) <= mp.total.error_estimate["volume"], (
        kind, mp.total.volume - V, mp.total.error_estimate["volume"])


# Default tolerance 1e-6, default ray budget (1M rays per solid).  Measured with
# `python bench/massprops.py` (2-core machine, session 10, e028766): 0.6-4.8 s per model
# (loft 11.2 s); 11 of the 16 converge, the actual errors meet the targets on all 16 (vase and
# loft against their corrected references: see models/make_models.py PLAIN_GAUSS and
# DIVERGENCE), and every estimate bounds its error.  A model that does not meet them
# would be a strict xfail here, with the measured figures.
DEFAULT_FAST = ["assembly_two", "box_with_holes", "bspline_block", "cone", "cylinder",
                "far_from_origin", "filleted_bracket", "huge_sphere", "loft", "nurbs_sphere",
                "plate_many_holes", "shelled_box", "sphere", "tiny_part", "torus", "vase"]
DEFAULT_SLOW = {}
_MEASURED = {}


def _default_params():
    out = []
    for name in sorted(REF["models"]):
        if name in DEFAULT_FAST:
            out.append(name)
        elif name in DEFAULT_SLOW:
            out.append(pytest.param(name, marks=pytest.mark.skipif(
                not os.environ.get("SOLIDRAY_SLOW_TESTS"),
                reason=DEFAULT_SLOW[name] + "; set SOLIDRAY_SLOW_TESTS=1 to run")))
        else:
            out.append(pytest.param(name, marks=pytest.mark.xfail(
                run=False, strict=True, reason=_MEASURED.get(name, "not measured"))))
    return out


@pytest.mark.parametrize("name", _default_params())
def test_model_default_tolerance_against_occt(name):
    # imported as mass_properties(path) and the CLI import it (fit 1e-8 at 1e-6)
    model = load_step(MODELS / REF["models"][name]["file"],
                      relative_tolerance=tolerances.fit_tolerance_rel(1e-6))
    mp = mass_properties(model)
    V, c, I = occt_ref(name)
    err, est, rel = check_against(mp.total, V, c, I, model.length_scale)
    assert rel["volume"] <= 1e-6
    assert rel["center_of_mass"] <= 1e-6
    assert rel["inertia"] <= 1e-5
    for k in err:
        assert err[k] <= est[k]


def test_unmodelled_cells_are_split_to_their_level():
    """Regression (bspline_block at 1e-6, session 10): two cells 2**-5 of the plane's side
    whose rays fell in three structure groups, which no kink or fold model fits, carried
    1.7e-7 and 1.5e-7 of the volume as error on estimates of 4e-10 and 2e-10 (their rule
    agreed with their children's by accident); the total estimate, 4.0e-7, held the 3.0e-7
    total error only by what other leaves over-charge.  Such cells are now split while
    larger than 2**-MASSPROPS_UNMODELLED_LEVELS of the plane while their content could
    exceed the tolerance (at 1e-6, down to that level): none is left coarser, and the
    volume error (4.8e-8 measured; ``python bench/massprops.py --leaf-errors 1e-7
    bspline_block`` gives the per-leaf figures) is well inside its estimate."""
    from solidray.massprops import _quadrature

    _, _, q = _quadrature(MODELS / REF["models"]["bspline_block"]["file"], 1e-6)
    assert q.converged
    lvl, _, _, nx, ny = q.leaves
    bare = ~q.leaf_uniform & (q.leaf_model == 0)
    assert bare.any()
    bare_level = tolerances.MASSPROPS_UNMODELLED_LEVELS - int(round(math.log2(max(nx, ny))))
    assert np.all(lvl[bare] + 1 >= bare_level)
    V = occt_ref("bspline_block")[0]
    # (moments are about the frame's centre: the volume is the first)
    assert abs(q.moments[0] - V) <= 0.5 * q.errors["quadrature"][0]


# ---------------------------------------------------------------------------------------
# The command line


@pytest.fixture
def commands(monkeypatch):
    monkeypatch.setitem(cli.COMMANDS, "massprops", ("solidray.massprops", "mass properties"))
    return cli.main


def test_cli_json_round_trip(commands, capsys):
    rc = commands(["massprops", str(MODELS / "assembly_two.step"), "--tolerance", "3e-2",
                   "--json", "--compare", "--density", "2"])
    out = capsys.readouterr().out
    assert rc == 0
    doc = json.loads(out)
    assert set(doc) >= {"file", "unit", "file_unit", "tolerance", "seconds", "solids",
                        "total"}
    assert doc["unit"] == "mm" and doc["file_unit"] == "millimetre"
    assert doc["tolerance"] == 3e-2
    assert [s["name"] for s in doc["solids"]] == ["base", "post"]
    for s in doc["solids"] + [doc["total"]]:
        assert set(s) >= {"name", "volume", "mass", "center_of_mass", "inertia",
                          "principal_moments", "error_estimate", "rays", "inconsistent_rays",
                          "reference", "relative_error"}
        assert set(s["error_estimate"]) >= {"volume", "center_of_mass", "inertia"}
        assert set(s["reference"]["spread"]) == {"volume", "center_of_mass", "inertia"}
        assert abs(s["mass"] - 2 * s["volume"]) <= 1e-12 * s["mass"]
        assert np.array(s["inertia"]).shape == (3, 3)
        assert s["relative_error"]["volume"] <= 3e-2
    V, c, I = occt_ref("assembly_two")
    assert abs(doc["total"]["reference"]["volume"] - V) <= 1e-9 * V
    assert json.loads(json.dumps(doc)) == doc


def test_cli_json_survives_occt_messages(commands, capfd, tmp_path):
    # OCCT's reader prints a file's defects on the process's stdout (found by a helper's
    # STEP hunt: "*** ERR StepReaderData : Unresolved Reference ***" before the JSON);
    # while it reads, file descriptor 1 goes to the warnings instead
    from solidray.cad_import import _occt_console
    got = []
    with _occt_console(got):
        os.write(1, b"\x1b[32;1m*** ERR StepReaderData : Unresolved Reference ***\x1b[0m\n")
    assert got == ["ERR StepReaderData : Unresolved Reference"]
    assert capfd.readouterr().out == ""
    text = (MODELS / "cylinder.step").read_text()
    end = text.index("ENDSEC;", text.index("DATA;"))
    path = tmp_path / "dangling.step"
    path.write_text(text[:end] + "#99998 = VERTEX_POINT('',#99997);\n" + text[end:])
    rc = commands(["massprops", str(path), "--tolerance", "1e-2", "--json"])
    assert rc == 0
    doc = json.loads(capfd.readouterr().out)   # whatever OCCT said, stdout is the JSON
    assert doc["solids"][0]["volume"] > 0


def test_cli_table_and_solid(commands, capsys):
    rc = commands(["massprops", str(MODELS / "assembly_two.step"), "--tolerance", "3e-2",
                   "--solid", "post", "--volume-only"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "post:" in out and "base:" not in out and "mm^3" in out and "time:" in out


@pytest.mark.parametrize("argv", [
    ["--tolerance", "0"], ["--tolerance", "-1"], ["--tolerance", "nan"], ["--density", "0"],
    ["--density", "nan"], ["--density", "-2"]])
def test_cli_absurd_options(commands, argv, capsys):
    with pytest.raises(SystemExit) as exc:
        commands(["massprops", str(MODELS / "sphere.step")] + argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    # one line naming the problem (argparse's usage block left to -h)
    assert len(err) == 1 and err[0].startswith("solidray massprops: error: argument --")
    assert "positive" in err[0] and err[0].endswith("(see solidray massprops -h)")


@pytest.mark.parametrize("argv, words", [
    (["massprops"], "required: file"),
    (["massprops", "x.step", "--bogus"], "unrecognized arguments: --bogus"),
    (["massprops", "x.step", "--tolerance", "abc"], "not a number"),
    ([], "required: COMMAND"),
    (["nosuchcommand"], "invalid choice"),
])
def test_cli_usage_errors_are_one_line(commands, argv, words, capsys):
    with pytest.raises(SystemExit) as exc:
        commands(argv)
    assert exc.value.code == 2
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert cap.out == "" and len(err) == 1, err
    assert err[0].startswith("solidray") and ": error: " in err[0] and words in err[0]


def test_cli_direction(commands, capsys):
    rc = commands(["massprops", str(MODELS / "cone.step"), "--tolerance", "1e-2", "--json",
                   "--direction", "1,2,3"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0
    want = (np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)).tolist()
    assert np.allclose(doc["direction"], want) and np.allclose(doc["solids"][0]["direction"], want)
    with pytest.raises(SystemExit) as exc:
        commands(["massprops", str(MODELS / "cone.step"), "--direction", "1,0"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--direction" in err[0]


def test_a_solid_asked_for_is_the_only_one_fitted():
    # (leave out what is not asked for: a helper's sweep found --solid fitting every
    # solid of a Fusion 360 file, 12 s of its import for one body)
    path = MODELS / "assembly_two.step"
    full = mass_properties(path, 1e-3)
    one = mass_properties(path, 1e-3, solid="post")
    (s,) = one.solids
    assert s.name == "post" and one.total.patches < full.total.patches
    want = [x for x in full.solids if x.name == "post"][0]
    assert s.volume == want.volume and np.array_equal(s.inertia, want.inertia)
    assert np.array_equal(s.center_of_mass, want.center_of_mass)


def test_cli_unknown_solid(commands, capsys):
    rc = commands(["massprops", str(MODELS / "assembly_two.step"), "--solid", "nope"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nope" in err


@pytest.mark.parametrize("argv, words", [
    (["--tolerance", "5e-324"], "tolerance must be relative"),   # ran, said "converged"
    (["--tolerance", "10"], "tolerance must be relative"),
    (["--density", "1e308"], "passes float64's range"),           # printed Infinity
    (["--density", "5e-324"], "below float64's normal range")])   # 1 significant digit
def test_cli_tolerance_and_density_out_of_range(commands, argv, words, capsys):
    # (a helper's hunt, session 13: each ran with exit 0)
    rc = commands(["massprops", str(MODELS / "cone.step")] + argv + ["--json"])
    cap = capsys.readouterr()
    assert rc == 2 and cap.out == ""
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err


def test_cli_absurd_thread_count(commands, capsys):
    # (session 19: --threads 100000 cut every cast into one-ray blocks on as many threads
    # and ran past two minutes on a 0.6 s part)
    rc = commands(["massprops", str(MODELS / "cone.step"), "--threads", "100000"])
    cap = capsys.readouterr()
    assert rc == 2 and cap.out == ""
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and "threads must be at most" in err[0], err


def test_more_threads_than_work_keeps_the_bits(cube_run):
    """Far more threads than cores or blocks: the casts' and corrections' blocks keep
    their minimum sizes (few threads get work), and the bits are those of one thread."""
    P, _ = cube_run
    a = mass_properties(P, 1e-2, threads=1).total
    b = mass_properties(P, 1e-2, threads=64).total
    assert b.rays == a.rays and b.volume == a.volume
    assert np.array_equal(b.inertia, a.inertia)
    assert np.array_equal(b.error_estimate["inertia"], a.error_estimate["inertia"])


def test_api_options_are_checked(cube_run):
    P, _ = cube_run
    for kw, words in [(dict(max_rays=0), "max_rays"), (dict(max_rays=1.5), "max_rays"),
                      (dict(max_rays=True), "max_rays"), (dict(tolerance=True), "tolerance"),
                      (dict(progress=5), "progress"), (dict(tolerance=1.0), "tolerance")]:
        with pytest.raises(ValueError, match=words):
            mass_properties(P, **kw)


BAD = sorted(p.name for p in (MODELS / "bad").glob("*.step"))
# cad_import turns these into a solid (with a note or a warning): massprops must succeed
READABLE = {"closed_shell.step", "solid_and_free_face.step"}


@pytest.mark.parametrize("bad", BAD + ["missing.step"])
def test_cli_bad_files(commands, bad, capsys):
    rc = commands(["massprops", str(MODELS / "bad" / bad), "--tolerance", "0.3"])
    err = capsys.readouterr().err.strip()
    if bad in READABLE:
        assert rc == 0
    else:
        assert rc == 2
        assert len(err.splitlines()) == 1 and err.startswith("solidray massprops: error:")


# ---------------------------------------------------------------------------------------
# Derived constants and the chip's depth


def test_hidden_share_from_the_gauss_rule():
    from solidray.massprops import _gauss, _hidden_share
    x = 0.5 - math.sqrt(0.15)                  # 3-point Gauss-Legendre on [0, 1]: 0.1127
    corner, boundary, own = _hidden_share(_gauss(3)[0])
    assert corner == pytest.approx(x)          # the gap between the children: (1 - (1-x) + x) / 2
    assert boundary == pytest.approx((0.5 - x) / 2)     # the widest gap, within a child
    assert own == pytest.approx(0.5 - x)       # a lazy leaf's own rows: the widest gap


def test_lazy_leaves_take_fewer_rays_within_their_estimates(monkeypatch):
    """A new child whose own rays and corners all see one structure is valued by its own
    rule, its children cast only where that matters (a lazy leaf, charged its 3 x 3
    rule's difference from its corners-and-centre rule).  On the translated Hermite torus
    (the divergence theorem as the reference) every estimate still bounds its error, with
    fewer rays than with every leaf tested (lazy leaves off: LAZY_LEVELS past the deepest
    level)."""
    P = torus(2.0, 0.75, 12, 8) + np.array([10.0, -4.0, 2.5])
    V, c, I = central(*divergence_moments(P))
    from solidray.massprops import _quadrature
    _, _, q = _quadrature(P, 1e-5)
    assert q.leaf_lazy.any() and not q.leaf_lazy.all()
    assert np.all(q.leaf_uniform[q.leaf_lazy])
    runs = {}
    for lazy in (True, False):
        if not lazy:
            monkeypatch.setattr(tolerances, "MASSPROPS_LAZY_LEVELS", 99)
        p = mass_properties(P, 1e-5).total
        err = {"volume": abs(p.volume - V),
               "center_of_mass": float(np.linalg.norm(p.center_of_mass - c)),
               "inertia": float(np.linalg.norm(p.inertia - I))}
        for k in err:
            assert err[k] <= p.error_estimate[k], (lazy, k, err[k], p.error_estimate[k])
        assert p.converged
        runs[lazy] = p.rays
    assert runs[True] < 0.9 * runs[False], runs   # 118k against 143k


def _boundary_points(per_side):
    """(4 per_side + 4, 2): points along the unit cell's boundary, and its corners."""
    s = (np.arange(per_side) + 0.5) / per_side
    z, o = np.zeros_like(s), np.ones_like(s)
    return np.concatenate([np.c_[s, z], np.c_[o, s], np.c_[s, o], np.c_[z, s],
                           [[0, 0], [1, 0], [1, 1], [0, 1]]])


def _widest_free_triangle(p, B, V):
    """The largest area of a triangle with its apex at ``p`` (2,) and its other corners
    among the boundary points ``B`` (k, 2) that holds none of the points ``V`` (m, 2)."""
    A, C = B[:, None, :], B[None, :, :]

    def cross(p, q, r):
        return ((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
                - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    area = 0.5 * np.abs(cross(p, A, C))
    free = np.ones(area.shape, bool)
    for v in V:
        d1, d2, d3 = cross(p, A, v), cross(A, C, v), cross(C, p, v)
        free &= ~(((d1 >= 0) & (d2 >= 0) & (d3 >= 0))
                  | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0)))
    return float(np.where(free, area, 0.0).max())


def test_hidden_share_holds_the_widest_value_free_triangle():
    """The share charged for a structure that only a child's corner ray sees is at least
    the area of every triangle with its apex at that probe and its other corners on the
    leaf's boundary that holds none of the leaf's value rays (a convex region the probe can
    see; the strip argument alone would give a leaf corner 0.056, but such a triangle from
    a leaf corner towards the opposite one covers 0.096)."""
    from solidray.massprops import _gauss, _hidden_share
    gx = _gauss(3)[0]
    corner = _hidden_share(gx)[0]
    rows = np.sort(np.concatenate([gx / 2, (1 + gx) / 2]))
    V = np.array([(x, y) for x in rows for y in rows])
    B = _boundary_points(96)
    widest = {(px, py): _widest_free_triangle(np.array([px, py]), B, V)
              for px in (0.0, 0.5, 1.0) for py in (0.0, 0.5, 1.0)}
    assert max(widest.values()) <= corner
    assert widest[(0.0, 0.0)] > gx.min() / 2 + 0.03    # not the edge strip's 0.056


def test_lazy_hidden_share_holds_the_widest_value_free_triangle():
    """A lazy leaf's value rays are its own 3 x 3 Gauss points, and a ray anywhere on its
    boundary that sees another structure charges it the widest gap between their rows
    (0.387 of its area).  Every triangle with its corners on the leaf's boundary (one of
    them at the probe) that holds none of those points is within that share (a convex
    region the probe can see: the widest found is 0.247; the gap's own strip, a
    quadrilateral, is 0.387 exactly)."""
    from solidray.massprops import _gauss, _hidden_share
    gx = _gauss(3)[0]
    own = _hidden_share(gx)[2]
    V = np.array([(x, y) for x in gx for y in gx])
    B = _boundary_points(48)
    widest = max(_widest_free_triangle(p, B, V) for p in B[::3])
    assert widest <= own
    assert widest > _hidden_share(gx)[1]     # wider than a tested leaf's 0.194


def test_repair_config_only_below_full_depth():
    from solidray.kernel import KernelConfig
    from solidray.massprops import kernel_config, repair_config
    assert repair_config(KernelConfig(max_depth=21)) is None
    assert repair_config(KernelConfig(max_depth=12)).max_depth == 21
    assert repair_config(KernelConfig(bits=8, max_depth=5)).max_depth == 16
    shallow = kernel_config(1e-6)
    assert shallow.max_depth < 21 and repair_config(shallow).bits == shallow.bits


def test_convergence_rows_and_outputs(tmp_path):
    from solidray.convergence import FIELDS, convergence_rows, write_outputs
    model = load_step(MODELS / "cylinder.step")
    rows = convergence_rows(model, tolerances=(1e-2, 1e-3), chips=((12, 9),),
                            deflections_rel=(1e-3, 1e-4))
    assert [r["method"] for r in rows] == (["solidray"] * 2 + ["solidray chip"]
                                           + ["trimesh on OCCT mesh"] * 2)
    for r in rows:
        assert set(r) == set(FIELDS) and r["seconds"] > 0
        for k in ("volume", "center_of_mass", "inertia"):
            assert 0 <= r[k] < 1e-2, (r["setting"], k)
    for r in rows[:3]:
        assert r["rays"] > 0 and r["estimate_volume"] >= r["volume"]
    paths = write_outputs(rows, tmp_path, "cylinder")
    assert sorted(os.path.basename(p) for p in paths) == ["convergence.csv", "convergence.md",
                                                         "convergence.png"]
    assert len((tmp_path / "convergence.csv").read_text().strip().splitlines()) == 1 + len(rows)
    assert (tmp_path / "convergence.png").stat().st_size > 1000
    assert "spread" not in (tmp_path / "convergence.md").read_text()
    write_outputs(rows, tmp_path / "s", "cylinder", {"volume": 0.0, "center_of_mass": 0.0,
                                                     "inertia": 3e-5})
    assert "OCCT's own spread" in (tmp_path / "s" / "convergence.md").read_text()


@pytest.mark.parametrize("argv, words", [
    (["--tolerances", "1e-2,nan"], "relative tolerances"),
    (["--tolerances", "5e-324"], "relative tolerances"),
    (["--out", "FILE"], "cannot make the folder")])
def test_convergence_cli_checks_before_the_work(argv, words, tmp_path, capsys):
    # (a helper's hunt, session 13: --out naming a file failed only after the whole run)
    f = tmp_path / "afile"
    f.write_text("x")
    argv = [str(f) if a == "FILE" else a for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    rc = cli.main(["convergence", str(MODELS / "cone.step")] + argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0], err
    assert not (tmp_path / "out").exists()


def test_edge_probes_lie_beside_the_projected_loops():
    """Every edge probe is within the offset's distance of a trim loop's projection (the loops
    evaluated by OCCT, independently of the fitted patches the probes go through), and
    every loop is probed.  (The probes' patch lookup is two sorted searches per loop: a
    thick loft's 635k loop points against a face's 41k patches once asked for 24 GiB.)"""
    from solidray.massprops import edge_probes, ray_frame
    model = load_step(MODELS / "box_with_holes.step")
    sm = model.solid_model(0)
    fr = ray_frame(sm.patches.control_points)
    a, b = edge_probes(sm, sm.patches, fr, 1e-6)
    delta = tolerances.MASSPROPS_PROBE_OFFSET_REL * fr.diag
    segs = []
    for f in sm.faces:
        for lp in f.loops:
            P = model.surface_points(f.index, lp[:, 0], lp[:, 1])
            q = (P - fr.center) @ fr.axes[:2].T
            segs.append(np.stack([q[:-1], q[1:]], axis=1))
    S = np.concatenate(segs)                       # (s, 2, 2)
    p = np.stack([a, b], axis=1)[:, None, :]       # (m, 1, 2)
    d = S[None, :, 1] - S[None, :, 0]
    t = np.clip(((p - S[None, :, 0]) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-300), 0, 1)
    dist = np.linalg.norm(p - (S[None, :, 0] + t[..., None] * d), axis=-1).min(axis=1)
    slack = 10 * model.tolerance + 1e-9 * fr.diag
    # (closer is possible: beside a corner, or another loop's edge)
    assert np.all(dist <= delta + slack)
    n_loops = sum(len(f.loops) for f in sm.faces)
    assert a.size >= 2 * tolerances.MASSPROPS_PROBES_PER_LOOP * n_loops * 0.9


def test_edge_probes_of_a_raw_patch_set_are_counted():
    """A raw patch set's edges are its patches' boundaries: each shared curve is probed
    once, at its middle, and thinned above MASSPROPS_PROBES_DENSE_TOLERANCE like the loops.
    (16 per patch before: 135k probes for the 8448-patch NURBS sphere as a raw array, which
    made 1e-2 cast 142k rays in 0.64 s where it needs 7.6k.)"""
    from solidray.massprops import edge_probes, ray_frame
    from solidray.patchset import PatchSet
    P = load_step(MODELS / "nurbs_sphere.step").patches.control_points
    ps = PatchSet.from_patches(P)
    fr = ray_frame(P)
    dense = edge_probes(ps, ps, fr, 1e-4)[0].size
    coarse = edge_probes(ps, ps, fr, 1e-2)[0].size
    assert 3.5 * len(P) <= dense <= 4.2 * len(P)      # ~2 curves per patch, both sides
    assert coarse <= 0.11 * dense + 2
    assert mass_properties(P, 1e-2).total.rays < 20000


# Session 15's exact-solid hunt (a helper's 61 solids with closed-form properties, at 1e-6):
# two orientations whose estimates fell below the actual error once the kink and fold
# models got their quadratic fits, frozen here with their rotations.
_HUNT_ROTATIONS = {
    "box": [[-0.5792111039221133, 0.5198956238082645, 0.6278718320153743],
            [0.3742881527590702, 0.8538495113308219, -0.36173110276048903],
            [-0.7241704742652312, 0.025486316821621446, -0.6891498907040021]],
    "hemisphere": [[-0.9074298862602062, 0.3588428846430884, -0.2186384816605172],
                   [0.12568395681501243, -0.2647151017024555, -0.956101175571906],
                   [-0.40096701176170496, -0.8950741304895845, 0.1951096010123618]],
}


@pytest.mark.parametrize("case", ["box", "hemisphere", "hemisphere_turned"])
def test_hunt_orientations_within_their_estimates(tmp_path, case):
    """A 1 x 2 x 3 box (two leaves where a projected corner pokes in, seen only at its tip
    by a boundary ray, held 2.2e-7 of the volume each on hidden-structure charges of
    2.5e-9: now split like unmodelled leaves) and a unit hemisphere whose base the rays
    graze (83 degrees: its rim projects to a thin ellipse, where coarse cells' conic kinks
    left 8e-7 of a second moment on estimates of 5e-11: now charged their difference from
    the line model).  Both reported converged with errors 2.4x-2.8x their estimates.
    ``hemisphere_turned``: the hemisphere turned 0.02 rad further about (1, 0.3, 0), where
    session 16's lifting of the fold's line-model charge wherever no face its rays miss
    reaches (tried, dropped) reported converged at 1e-6 with errors 1.2x-1.4x its
    estimates (a reviewer's case: the conic folds of the dome fit the rays, not what lies
    between them)."""
    import cadquery as cq
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Transform
    from OCP.gp import gp_Trsf
    R = np.array(_HUNT_ROTATIONS[case.replace("_turned", "")])
    if case == "hemisphere_turned":
        axis = np.array([1.0, 0.3, 0.0]) / math.hypot(1.0, 0.3)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = (np.eye(3) + math.sin(0.02) * K + (1 - math.cos(0.02)) * K @ K) @ R
    if case == "box":
        shape = cq.Solid.makeBox(1.0, 2.0, 3.0)
        V, c = 6.0, np.array([0.5, 1.0, 1.5])
        I = V / 12.0 * np.diag([2 ** 2 + 3 ** 2, 1 ** 2 + 3 ** 2, 1 ** 2 + 2 ** 2])
    else:
        shape = cq.Solid.makeSphere(1.0, angleDegrees1=0, angleDegrees2=90)
        V, c = 2.0 * math.pi / 3.0, np.array([0.0, 0.0, 3.0 / 8.0])
        I = V * np.diag([83.0 / 320.0, 83.0 / 320.0, 2.0 / 5.0])
    tr = gp_Trsf()
    tr.SetValues(*R[0], 0.0, *R[1], 0.0, *R[2], 0.0)
    shape = cq.Shape.cast(BRepBuilderAPI_Transform(shape.wrapped, tr, True).Shape())
    path = tmp_path / f"{case}.step"
    cq.exporters.export(cq.Workplane().add(shape), str(path))
    mp = mass_properties(path, tolerance=1e-6)
    s = mp.solids[0]
    assert s.converged
    est = s.error_estimate
    assert abs(s.volume - V) <= est["volume"]
    assert np.linalg.norm(np.asarray(s.center_of_mass) - R @ c) <= est["center_of_mass"]
    assert np.linalg.norm(np.asarray(s.inertia) - R @ I @ R.T) <= est["inertia"]


def test_grazed_flat_half_ellipsoid_within_its_estimate(tmp_path):
    """A flat half ellipsoid (semi-axes 3, 1, 0.08, its planar base the GTrsf image of a
    hemisphere's: an exact rim), rotated and moved, with the rays 0.02 off its base's
    plane (|n.d| = 0.02): the silhouette is a thin ellipse, whose ends' conic folds are
    fitted to the rays but not between them.  Session 16 tried lifting a fold's
    line-model charge wherever no face its rays miss reaches its cell: this run's centre
    and inertia errors were then 1.24x and 1.30x their estimates (a helper's exact-solid
    hunt).  The run spends the 1M-ray budget (about 12 s)."""
    import cadquery as cq
    from OCP.BRepBuilderAPI import BRepBuilderAPI_GTransform, BRepBuilderAPI_Transform
    from OCP.gp import gp_GTrsf, gp_Mat, gp_Trsf
    a, b, c = 3.0, 1.0, 0.08
    hs = cq.Solid.makeSphere(1.0, angleDegrees1=0, angleDegrees2=90)
    g = gp_GTrsf()
    g.SetVectorialPart(gp_Mat(a, 0, 0, 0, b, 0, 0, 0, c))
    half = BRepBuilderAPI_GTransform(hs.wrapped, g, True).Shape()
    rng = np.random.default_rng(102)
    Q, Rr = np.linalg.qr(rng.normal(size=(3, 3)))
    R = Q * np.sign(np.diag(Rr))
    if np.linalg.det(R) < 0:
        R[:, 0] = -R[:, 0]
    t = np.random.default_rng(102).uniform(-50.0, 50.0, 3)
    tr = gp_Trsf()
    tr.SetValues(*R[0], t[0], *R[1], t[1], *R[2], t[2])
    shape = cq.Shape.cast(BRepBuilderAPI_Transform(half, tr, True).Shape())
    path = tmp_path / "half_ellipsoid.step"
    cq.exporters.export(cq.Workplane().add(shape), str(path))
    V = 2.0 * math.pi * a * b * c / 3.0
    zc = 3.0 * c / 8.0
    S = V / 5.0 * np.array([a * a, b * b, c * c])      # second moments about the centre
    szz = S[2] - V * zc * zc
    I = np.diag([S[1] + szz, S[0] + szz, S[0] + S[1]])
    w = np.array([0.0129, -0.9995, 0.0]) / math.hypot(0.0129, 0.9995)
    d = R @ (math.sqrt(1.0 - 0.02 ** 2) * w + np.array([0.0, 0.0, 0.02]))
    mp = mass_properties(path, tolerance=1e-6, direction=d)
    s_ = mp.solids[0]
    est = s_.error_estimate
    assert abs(s_.volume - V) <= est["volume"]
    assert np.linalg.norm(np.asarray(s_.center_of_mass) - (R @ [0.0, 0.0, zc] + t)) <= \
        est["center_of_mass"]
    assert np.linalg.norm(np.asarray(s_.inertia) - R @ I @ R.T) <= est["inertia"]


def _reviewer_half_ellipsoid():
    """The frame and the two faces' footprints of the reviewer's half ellipsoid (semi-axes
    2.708, 1.464, 0.059 along the columns of a rotation, centre (0.7, -0.3, 0.2), cut
    through the centre by the plane conjugate to ``nu``), as its analytic caster had them
    (the frame of the ellipsoid's axis-aligned box).  Face 0 is the curved half, face 1
    the cut: an ellipse, {c + Lm u : |u| <= 1, u . nu = 0}."""
    axis = np.array([0.98342803, -0.16621585, -0.07239893])
    axis /= np.linalg.norm(axis)
    ang = 1.2681167059923668
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K
    Lm = R @ np.diag([2.708, 1.464, 0.059])
    c = np.array([0.7, -0.3, 0.2])
    nu = np.array([-0.94394648, 0.24776693, 0.2181206])
    nu /= np.linalg.norm(nu)
    h = np.sqrt(np.diag(Lm @ Lm.T))
    corners = np.array([c + np.array([x, y, z]) * h for x in (-1, 1) for y in (-1, 1)
                        for z in (-1, 1)])
    fr = ray_frame(corners, DIRECTION)
    box = []
    for plane in (False, True):
        row = []
        for e in fr.axes[:2]:
            g = Lm.T @ e
            if plane:
                g = g - (g @ nu) * nu
            mid, half = e @ (c - fr.center), np.linalg.norm(g)
            row += [mid - half, mid + half]
        box.append(row)
    return fr, np.array(box), np.array([0, 1])


@pytest.mark.parametrize("unseen", [None, True, False])
def test_conic_fold_that_fits_every_ray_is_still_uncertain(unseen):
    """A reviewer's half ellipsoid (semi-axes 2.708, 1.464, 0.059, rotated, cut through its
    centre): its fold is exactly a conic, so the conic model fits the cell's 45 rays to
    rounding and its rules agree to 1e-18, while a structure none of them sees (entering
    the ellipsoid, leaving through the cut: 2.6e-6 of the cell's volume) leaves its value
    5.2e-7 off the cell's moments (a 1600 x 1600 Gauss grid of rays, frozen in
    tests/data/fold_cell_half_ellipsoid.npz).  The run had converged at 1e-6 with its
    volume error 12x its estimate.  A model on a conic whose cell a face none of its rays
    crosses may reach (here the cut: ``unseen`` True, or None when no footprints are
    known) is charged its difference from the line model's, which covers it; without
    that charge (``unseen`` False: no such face) the estimate falls short."""
    from solidray.massprops import _gauss, _singular_corrections
    d = np.load(Path(__file__).parent / "data" / "fold_cell_half_ellipsoid.npz")
    co, ck, unc, kind = _singular_corrections(
        d["ra"][None], d["rb"][None], np.ascontiguousarray(d["T"][None]),
        d["sig"][None].astype(np.int64), d["nc"][None].astype(np.int64),
        d["faces"][None].astype(np.int64), d["w"][None], d["rect"][None], 9,
        *_gauss(tolerances.MASSPROPS_MODEL_GAUSS), tolerances.MASSPROPS_MODEL_DET_MIN,
        tolerances.MASSPROPS_MODEL_PIVOT_MIN,
        unseen=None if unseen is None else np.array([unseen]))
    assert kind[0] == 2
    T, w, ra, rb = d["T"], d["w"], d["ra"], d["rb"]
    rows = np.stack([T[:, 0], ra * T[:, 0], rb * T[:, 0], T[:, 1], ra * ra * T[:, 0],
                     rb * rb * T[:, 0], T[:, 2], ra * rb * T[:, 0], ra * T[:, 1],
                     rb * T[:, 1]], axis=1)
    base = w[:, None] * rows
    own = base[:9].sum(axis=0) + co[0]
    kids = base[9:].sum(axis=0) + ck[0]
    est = tolerances.MASSPROPS_CHILD_ERROR_FACTOR * np.abs(own - kids) + unc[0]
    assert np.all(np.abs(kids - d["ref"]) <= est) == (unseen is not False)


def test_footprints_find_the_face_a_fold_cell_misses():
    """The reviewer's fold cell (tests/data/fold_cell_half_ellipsoid.npz): its rays cross
    only the curved face 0, and the cut's footprint (face 1) reaches it, so
    :func:`_unseen_faces` flags it; with face 1 counted as crossed, or its footprint
    moved off the cell, it does not."""
    from solidray.massprops import _footprint_index, _unseen_faces
    d = np.load(Path(__file__).parent / "data" / "fold_cell_half_ellipsoid.npz")
    fr, box, face = _reviewer_half_ellipsoid()
    rect = d["rect"][None].astype(float)
    faces = d["faces"][None].astype(np.int64)
    assert set(faces[faces >= 0].tolist()) == {0}
    a0, a1, b0, b1 = rect[0]
    # both footprints meet the cell (the cut's reaches 0.584 of the cell's 0.578..0.612)
    assert np.all(box[:, [0, 2]] < [a1, b1]) and np.all(box[:, [1, 3]] > [a0, b0])
    assert _unseen_faces(rect, faces, *_footprint_index(box, face, fr))[0]
    crossed = faces.copy()
    crossed[0, 0, 1] = 1
    assert not _unseen_faces(rect, crossed, *_footprint_index(box, face, fr))[0]
    off = box.copy()
    off[1, :2] = [a1 + 1e-3, a1 + 2e-3]
    assert not _unseen_faces(rect, faces, *_footprint_index(off, face, fr))[0]


def test_unseen_faces_against_brute_force():
    """:func:`_unseen_faces` with its bins against a direct loop over every footprint,
    on random cells, faces and boxes (boxes reaching past the plane and tiny ones)."""
    from solidray.massprops import _footprint_index, _unseen_faces
    rng = np.random.default_rng(7)
    fr = ray_frame(rng.uniform(-1.0, 1.0, (5, 4, 4, 3)), DIRECTION)
    lo, hi = fr.lo, fr.hi
    nbox, ncell = 300, 500
    c = rng.uniform(lo - 0.1, hi + 0.1, (nbox, 2))
    half = (hi - lo) * 10.0 ** rng.uniform(-4.0, -0.5, (nbox, 2))
    box = np.column_stack([c[:, 0] - half[:, 0], c[:, 0] + half[:, 0],
                           c[:, 1] - half[:, 1], c[:, 1] + half[:, 1]])
    face = rng.integers(0, 12, nbox)
    cc = rng.uniform(lo, hi, (ncell, 2))
    ch = (hi - lo) * 10.0 ** rng.uniform(-3.0, -1.0, (ncell, 2))
    rect = np.column_stack([cc[:, 0] - ch[:, 0], cc[:, 0] + ch[:, 0],
                            cc[:, 1] - ch[:, 1], cc[:, 1] + ch[:, 1]])
    # each cell's rays cross a few of the 12 faces (a -1 ends a ray's list)
    own = np.argsort(rng.uniform(size=(ncell, 12)), axis=1)[:, :3]
    faces = np.take_along_axis(own, rng.integers(0, 3, (ncell, 45 * 4)), axis=1)
    faces = faces.reshape(ncell, 45, 4)
    faces[rng.uniform(size=faces.shape[:2]) < 0.5, 1:] = -1
    got = _unseen_faces(rect, faces, *_footprint_index(box, face, fr))
    want = np.zeros(ncell, bool)
    for k in range(ncell):
        seen = set()
        for row in faces[k]:
            for f in row:
                if f < 0:
                    break
                seen.add(int(f))
        meets = ((box[:, 0] <= rect[k, 1]) & (box[:, 1] >= rect[k, 0])
                 & (box[:, 2] <= rect[k, 3]) & (box[:, 3] >= rect[k, 2]))
        want[k] = any(int(f) not in seen for f in face[meets])
    assert want.any() and not want.all()
    assert np.array_equal(got, want)


@pytest.mark.parametrize("name", ["torus", "box_with_holes"])
def test_footprints_hold_their_faces(name):
    """:func:`footprints` hold the projection of every point of each face that lies on
    the face (Bernstein evaluation written here, 13 x 13 points per patch, kept where the
    model's trim says so), in a box of that face; on the plate with holes, the trimmed
    faces' sub-patches that hold none of the face are left out."""
    from solidray.massprops import footprints
    model = load_step(MODELS / f"{name}.step")
    ps = model.patches
    fr = ray_frame(ps.control_points, DIRECTION)
    box, face = footprints(model, ps, fr)
    n_all = len(box)
    if name == "torus":     # one face of 6144 patches: a sample of them
        ps = ps.subset(np.arange(0, len(ps), 41))
        box, face = footprints(model, ps, fr)
    s = np.linspace(0.0, 1.0, 13)
    B = np.stack([(1 - s) ** 3, 3 * s * (1 - s) ** 2, 3 * s * s * (1 - s), s ** 3], axis=1)
    pts = np.einsum("ui,vj,pijc->puvc", B, B, ps.control_points).reshape(len(ps), -1, 3)
    pm = ps.param_map
    S, T = np.meshgrid(s, s, indexing="ij")
    u = pm[:, 0:1] + S.ravel()[None] * (pm[:, 1:2] - pm[:, 0:1])
    v = pm[:, 2:3] + T.ravel()[None] * (pm[:, 3:4] - pm[:, 2:3])
    pf = np.broadcast_to(ps.face[:, None], u.shape)
    on = model.face_contains(pf.ravel(), u.ravel(), v.ravel()).reshape(u.shape)
    loc = (pts - fr.center) @ fr.axes[:2].T

    def held(f, q):
        bx = box[face == f]
        return ((q[:, None, 0] >= bx[None, :, 0]) & (q[:, None, 0] <= bx[None, :, 1])
                & (q[:, None, 1] >= bx[None, :, 2])
                & (q[:, None, 1] <= bx[None, :, 3])).any(axis=1)

    missed = 0
    for f in np.unique(pf):
        assert held(f, loc[on & (pf == f)]).all(), f"face {f}"
        missed += int((~held(f, loc[~on & (pf == f)])).sum())
    if name == "box_with_holes":     # the plates' squares lose their holes' sub-patches
        assert missed > 0
    else:
        assert n_all == len(model.patches) * 16 and not (~on).any()



def test_a_thin_tube_is_fitted_again_closely_enough(tmp_path):
    """Session 22's sweep: a 2 in x 0.065 in tube 25 in long (diagonal x area / volume 773,
    where compact parts have 10-60).  At the fit a tolerance of 1e-4 asks for, its fit term
    alone took 1.3x the volume's and 5.8x the inertia's tolerance at 1e-5, and 0.58 of the
    inertia's at 1e-4, which stopped at the 1M-ray budget, not converged; it is now fitted
    again until the term is about MASSPROPS_REFIT_TARGET of the tolerance (and converges
    at 1e-4 in 786k rays: ``python bench/sweep.py long_tube``; here a smaller budget)."""
    import cadquery as cq
    tmp = tmp_path / "thin_tube.step"
    cq.exporters.export(cq.Workplane("XZ").circle(25.4).circle(23.749).extrude(635), str(tmp))
    exact = math.pi * (25.4 ** 2 - 23.749 ** 2) * 635
    mp = mass_properties(tmp, 1e-4, max_rays=150_000)
    s = mp.solids[0]
    terms = s.error_estimate["terms"]
    for k, ref in (("volume", s.volume), ("inertia", max(s.principal_moments))):
        assert terms["fit"][k] <= tolerances.MASSPROPS_REFIT_SHARE * 1e-4 * ref
    assert abs(s.volume - exact) <= s.error_estimate["volume"]
    assert s.rays <= 150_000 + 20_000 and not s.converged
    # a model given as it was imported keeps its fit (the caller's)
    model = load_step(tmp, relative_tolerance=tolerances.fit_tolerance_rel(1e-5))
    n = len(model.patches)
    kept = mass_properties(model, 1e-5, max_rays=20_000)
    assert kept.solids[0].patches == n == len(model.patches)
    assert kept.solids[0].error_estimate["terms"]["fit"]["volume"] > 1e-5 * kept.total.volume


def test_refit_fits_the_kept_solid_again(monkeypatch):
    """With a share that every fit exceeds, each solid of a path whose fit term is not zero
    is fitted again (more patches), once, from the OCCT solid its import kept (the file is
    read once), and the answer still holds its estimate; a model is not, unless asked."""
    from solidray import cad_import
    monkeypatch.setattr(tolerances, "MASSPROPS_REFIT_SHARE", 1e-12)
    monkeypatch.setattr(tolerances, "MASSPROPS_REFIT_TARGET", 1e-30)  # (to the finest fit)
    reads = []
    real = cad_import.read_step
    # (load_step's call; read_step calls itself once more inside, without messages)
    monkeypatch.setattr(cad_import, "read_step",
                        lambda *a, **k: (reads.append(a) if len(a) > 1 else None) or real(*a, **k))
    path = MODELS / "assembly_two.step"
    plain = mass_properties(load_step(path, relative_tolerance=tolerances.fit_tolerance_rel(1e-2)),
                            1e-2)
    reads.clear()
    again = mass_properties(path, 1e-2)
    assert len(reads) == 1
    asked = mass_properties(load_step(path, relative_tolerance=tolerances.fit_tolerance_rel(1e-2)),
                            1e-2, refit=True)
    ref = {s.name: s for s in plain.solids}
    for s in again.solids:
        assert s.name in ref and s.patches >= ref[s.name].patches
    assert sum(s.patches for s in again.solids) > sum(s.patches for s in plain.solids)
    assert [s.patches for s in asked.solids] == [s.patches for s in again.solids]
    exact = 8000.0 + math.pi * 4.0 ** 2 * 25.0
    assert abs(again.total.volume - exact) <= again.total.error_estimate["volume"]
