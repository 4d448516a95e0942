"""Volume, centre of mass and inertia of solids by ray casting, to a requested tolerance.

The method
----------
All rays run in one fixed, generic direction :data:`DIRECTION` (not along an axis, an
axis plane or a diagonal of the axes, so that no face of a typical CAD part is parallel to
it).  Two more unit vectors ``e1, e2`` complete a right-handed orthonormal frame
``(e1, e2, d)``; a point is ``x = c + a e1 + b e2 + t d`` with ``c`` the centre of the
solid's control-point box.  Along one ray (fixed ``a, b``) the solid is a union of spans
``[t_in, t_out]`` (:func:`solidray.grouping.spans`), and the integrals of
``1, t, t^2`` over them are exact:

    T0 = sum (t_out - t_in),  T1 = sum (t_out^2 - t_in^2) / 2,  T2 = sum (t_out^3 - t_in^3) / 3.

The ten moments ``int 1, a, b, t, a^2, b^2, t^2, ab, at, bt dV`` are then integrals over the
projection plane of ``T0, a T0, b T0, T1, a^2 T0, b^2 T0, T2, ab T0, a T1, b T1``, and the
global moments follow by the rotation ``R = [e1 e2 d]`` (exact linear algebra, done about
``c`` so that a part far from the origin loses no digits).

Quadrature over the projection plane
------------------------------------
The chord function is smooth inside the projection of one sequence of faces, but it has
square-root singularities at silhouettes and kinks where an edge projects, so a uniform
grid converges like ``h^1.5``.  The plane (the projection of the solid's control-point
box) is covered by a quadtree of cells; each cell holds a tensor Gauss-Legendre rule with
``GAUSS_POINTS`` squared rays.  A cell is tested by evaluating its four children: its error
estimate is ``|Q_cell - sum Q_children|`` per moment (the children's sum is the value
used), plus a bound for any inconsistent ray in it.  Refinement is greedy and global:
each round, the leaves whose scaled errors are largest are split until the remaining
ones sum to half the quadrature budget; leaves whose rays (own and children's) do not all
cross the same sequence of faces with the same entry/exit pattern are split regardless
while larger than ``2**-STRUCTURE_LEVELS`` of the plane (this is what catches a feature
that the coarse rays straddle by luck).  All cells of a round are cast in one batch
through one BVH.

Tolerance
---------
``tolerance`` is relative (default 1e-6): the estimated error of the volume is at most
``tolerance * V``, of the centre of mass at most ``tolerance * diag`` (the solid's box
diagonal), of the inertia tensor (Frobenius norm, which bounds every entry and every
principal moment) at most ``tolerance * I_max`` (the largest principal moment), V and I_max
from the first, coarse, pass.  The quadrature gets ``QUADRATURE_SHARE`` of it; the other
terms of the budget are measured, not allotted.

Error budget (each reported separately, per quantity)
-----------------------------------------------------
``quadrature``: the sum of the accepted cells' estimates.  ``fixed_point``: the chip's
L-bit quantization, ``2**-(L+1)`` of the patch's box per crossing, divided by ``|n . d|``
(at most the crossing's certified t-bracket).  ``result_size``: half the crossing's t-bracket,
the error of the chip's own answer at termination.  With ``refine=True`` (the default)
Newton replaces the chip's t by the float64 root, so these two are reported for
information and the ``newton`` term (the root's measured residual over ``|n . d|``) counts
instead; a crossing whose Newton did not converge counts its half-bracket.  ``fit``: the
CAD-to-bicubic fit, sum over faces of area x measured fit error (x the face's distance
from ``c`` for higher moments).  ``inconsistent``: rays that grouping could not resolve are
integrated as empty and charged their full box chord.  The ``total`` is the sum of the
terms that count.

Tiles and threads
-----------------
Every quadtree cell is an independent tile: its rays, its ten partial sums.  A round casts
its cells' rays in one call (the kernel splits them across threads in fixed chunks, and
its output does not depend on the thread count); partial sums reduce by addition in cell
order.  The result is the same bits whatever ``threads`` is.
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .bezier import grid_derivatives

from . import tolerances
from .allhits import build_bvh, check_patches
from .kernel import KernelConfig
from .patchset import PatchSet

__all__ = ["DIRECTION", "MassProperties", "SolidProperties", "mass_properties",
           "ray_frame", "integrate_rays", "kernel_config", "moments_to_properties",
           "add_arguments", "run"]

#: The ray direction: (pi/10, e/10, 1) normalized.  Its components are irrational-ish and
#: pairwise different, so it is not along an axis, an axis plane or a 45-degree diagonal.
DIRECTION = np.array([math.pi / 10.0, math.e / 10.0, 1.0]) / math.sqrt(
    (math.pi / 10.0) ** 2 + (math.e / 10.0) ** 2 + 1.0)

#: The first axis of the projection plane is this vector minus its component along
#: DIRECTION (normalized): also generic, so grid lines do not line up with projected edges.
_AXIS_HINT = np.array([math.sqrt(2.0) - 1.0, 1.0, math.sqrt(3.0) - 1.0])

#: Gauss-Legendre points per cell side (a cell casts GAUSS_POINTS**2 rays).
GAUSS_POINTS = 3

#: The ten moments in the ray frame, in this order.
MOMENTS = ("1", "a", "b", "t", "aa", "bb", "tt", "ab", "at", "bt")

_ROUND_WIDTH = 72


# ---------------------------------------------------------------------------------------
# Frame and kernel configuration


@dataclass(frozen=True)
class RayFrame:
    """The ray frame of one solid.

    Attributes
    ----------
    center : (3,) float
        ``c``: the centre of the solid's control-point box.
    axes : (3, 3) float
        Rows ``e1, e2, d``.
    lo, hi : (2,) float
        The projection plane's rectangle in ``(a, b)``.
    t_lo, t_hi : float
        Extent of the solid along ``d`` relative to ``c``; rays start at ``t_start < t_lo``.
    t_start : float
    diag : float
        The box diagonal.
    """

    center: np.ndarray
    axes: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    t_lo: float
    t_hi: float
    t_start: float
    diag: float

    def origins(self, a, b):
        """(n, 3) float: ray origins for plane points ``a, b`` ((n,) float)."""
        e1, e2, d = self.axes
        return (self.center + a[:, None] * e1 + b[:, None] * e2 + self.t_start * d)


def ray_frame(control_points, direction=DIRECTION) -> RayFrame:
    """The frame and projection rectangle of a patch set ((P, 4, 4, 3) float).

    The rectangle is the projection of the control points (which contain the surface),
    widened by 1e-9 of the diagonal so that no ray is exactly on its edge.
    """
    pts = np.asarray(control_points, float).reshape(-1, 3)
    lo3, hi3 = pts.min(axis=0), pts.max(axis=0)
    c = 0.5 * (lo3 + hi3)
    diag = tolerances.length_scale(pts)
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    e1 = _AXIS_HINT - (_AXIS_HINT @ d) * d
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    axes = np.array([e1, e2, d])
    loc = (pts - c) @ axes.T
    pad = tolerances.MASSPROPS_PLANE_PAD_REL * diag
    lo = loc[:, :2].min(axis=0) - pad
    hi = loc[:, :2].max(axis=0) + pad
    t_lo, t_hi = float(loc[:, 2].min()), float(loc[:, 2].max())
    return RayFrame(c, axes, lo, hi, t_lo, t_hi, t_lo - tolerances.MASSPROPS_START_REL * diag,
                    diag)


def kernel_config(tolerance: float, bits: int = 24, max_depth: int | None = None,
                  refine: bool = True) -> KernelConfig:
    """The chip's configuration for a mass-property tolerance.

    With ``refine=True`` Newton on the float64 patch gives each crossing's t, so the chip
    only has to separate crossings and certify where they are:
    ``MASSPROPS_REFINED_DEPTH`` levels (measured: ``bench/massprops.py --depths``).
    Without refinement the crossing's t is the result's, whose error ~``2**-D`` of the
    patch must stay below the tolerance: ``D = ceil(log2(1 / tolerance)) + 2``.
    """
    if max_depth is None:
        if refine:
            max_depth = tolerances.MASSPROPS_REFINED_DEPTH
        else:
            max_depth = int(math.ceil(math.log2(1.0 / tolerance))) + 2
        max_depth = max(1, min(max_depth, 2 * bits))
    return KernelConfig(bits=bits, max_depth=max_depth)


# ---------------------------------------------------------------------------------------
# Compiled helpers


@njit(cache=True, nogil=True)
def _ray_sums(n_rays, ray, t_in, t_out, t_shift):
    """Per ray: T0, T1, T2 of its spans with t measured from ``t_shift`` (exact forms)."""
    out = np.zeros((n_rays, 3))
    for k in range(ray.shape[0]):
        r = ray[k]
        a = t_in[k] - t_shift
        b = t_out[k] - t_shift
        L = b - a
        out[r, 0] += L
        out[r, 1] += 0.5 * L * (a + b)
        out[r, 2] += L * (a * a + a * b + b * b) / 3.0
    return out


@njit(cache=True, nogil=True)
def _signatures(n_rays, ray, face, kind):
    """Per ray: a 61-bit hash of its crossings' (face, kind) sequence and their count.

    Crossings must be sorted by (ray, t).  Two rays with the same signature cross the same
    faces in the same order, entering and leaving the same way.
    """
    mod = (1 << 61) - 1
    sig = np.zeros(n_rays, np.int64)
    cnt = np.zeros(n_rays, np.int64)
    for k in range(ray.shape[0]):
        r = ray[k]
        h = (face[k] + 2) * 3 + (kind[k] + 1) + 1
        sig[r] = (sig[r] * 1000003 + h) % mod
        cnt[r] += 1
    for r in range(n_rays):
        sig[r] = (sig[r] * 1000003 + cnt[r]) % mod
    return sig


@njit(cache=True, nogil=True)
def _crossing_errors(cp, patch, u, v, t, t_lo, t_hi, normal, o, d, ray, bits, newton_rel,
                     cos_floor):
    """Per crossing: (fixed point, result size, newton) bounds on its t error.

    fixed point: ``2**-(bits+1)`` of the patch box's largest side over ``|n . d|``;
    result size: half the certified bracket ``t_hi - t_lo``; newton: the float64
    residual ``|S(u, v) - o - t d|`` over ``|n . d|`` where it is below ``newton_rel`` of
    the patch size (converged), else the half bracket.  Each is capped by the half
    bracket plus the residual, since the bracket certifies where the root is.
    """
    n = patch.shape[0]
    out = np.empty((n, 3))
    for k in range(n):
        p = patch[k]
        r = ray[k]
        bu = np.empty(4)
        bv = np.empty(4)
        s = u[k]
        q = v[k]
        bu[0] = (1 - s) ** 3
        bu[1] = 3 * s * (1 - s) ** 2
        bu[2] = 3 * s * s * (1 - s)
        bu[3] = s ** 3
        bv[0] = (1 - q) ** 3
        bv[1] = 3 * q * (1 - q) ** 2
        bv[2] = 3 * q * q * (1 - q)
        bv[3] = q ** 3
        res2 = 0.0
        big = 0.0
        for c in range(3):
            x = 0.0
            lo = cp[p, 0, 0, c]
            hi = lo
            for i in range(4):
                for j in range(4):
                    w = cp[p, i, j, c]
                    x += bu[i] * bv[j] * w
                    lo = min(lo, w)
                    hi = max(hi, w)
            big = max(big, hi - lo)
            e = x - o[r, c] - t[k] * d[r, c]
            res2 += e * e
        res = math.sqrt(res2)
        cosv = abs(normal[k, 0] * d[r, 0] + normal[k, 1] * d[r, 1] + normal[k, 2] * d[r, 2])
        cosv = max(cosv, cos_floor)
        half = 0.5 * (t_hi[k] - t_lo[k])
        cap = half + res
        out[k, 0] = min(math.ldexp(big, -(bits + 1)) / cosv, cap)
        out[k, 1] = half
        if res <= newton_rel * big:
            # float64 rounding of the residual itself: a few ulps of the coordinates
            ulp = 8.0 * 1.1102230246251565e-16 * (abs(o[r, 0]) + abs(o[r, 1]) + abs(o[r, 2])
                                                  + abs(t[k]))
            out[k, 2] = min((res + ulp) / cosv, cap)
        else:
            out[k, 2] = cap
    return out


@njit(cache=True, nogil=True)
def _ray_bounds(n_rays, ray, t, err, t_shift):
    """Per ray and error kind: D0 = sum dt, D1 = sum |t| dt, D2 = sum t^2 dt (t from t_shift)."""
    m = err.shape[1]
    out = np.zeros((n_rays, m, 3))
    for k in range(ray.shape[0]):
        r = ray[k]
        tl = abs(t[k] - t_shift)
        for j in range(m):
            e = err[k, j]
            out[r, j, 0] += e
            out[r, j, 1] += tl * e
            out[r, j, 2] += tl * tl * e
    return out


def _moment_rows(a, b, T):
    """(n, 10) float: the ten integrands at plane points a, b for ray sums T (n, 3)."""
    T0, T1, T2 = T[:, 0], T[:, 1], T[:, 2]
    return np.column_stack([T0, a * T0, b * T0, T1, a * a * T0, b * b * T0, T2,
                            a * b * T0, a * T1, b * T1])


def _bound_rows(a, b, D):
    """(n, 10) float: the ten integrands' bounds from per-ray (D0, D1, D2) (n, 3)."""
    aa, bb = np.abs(a), np.abs(b)
    return _moment_rows(aa, bb, D)


# ---------------------------------------------------------------------------------------
# Casting one batch of rays


@dataclass
class _Solid1:
    """What the integrator needs of one solid."""

    source: object          # what spans() takes: a model with face_contains, or a PatchSet
    patches: PatchSet
    frame: RayFrame
    bvh: object


@dataclass
class _Cast:
    T: np.ndarray           # (n, 3)
    sig: np.ndarray         # (n,) int
    bad: np.ndarray         # (n,) bool
    bounds: np.ndarray      # (n, 3, 3): fixed point, result size, newton x (D0, D1, D2)
    inconsistent: int
    repaired: int
    crossings: int


def _make_caster(solid: _Solid1, config: KernelConfig, refine: bool, threads):
    from .grouping import spans

    fr = solid.frame
    d = fr.axes[2]
    face_of = solid.patches.face
    cp = solid.patches.control_points
    newton_rel = tolerances.NEWTON_RESIDUAL_REL
    cos_floor = tolerances.MASSPROPS_COS_FLOOR

    block = tolerances.MASSPROPS_CAST_BLOCK

    def cast(a, b) -> _Cast:
        if a.shape[0] > block:
            # fixed blocks bound the memory of the chip's results (grazing rays near a
            # silhouette return many); the blocks do not depend on the thread count
            parts = [cast(a[s:s + block], b[s:s + block]) for s in range(0, a.shape[0], block)]
            return _Cast(np.concatenate([p.T for p in parts]),
                         np.concatenate([p.sig for p in parts]),
                         np.concatenate([p.bad for p in parts]),
                         np.concatenate([p.bounds for p in parts]),
                         sum(p.inconsistent for p in parts), sum(p.repaired for p in parts),
                         sum(p.crossings for p in parts))
        o = fr.origins(a, b)
        n = o.shape[0]
        dd = np.broadcast_to(d, o.shape)
        s = spans(solid.source, o, dd, config, bvh=solid.bvh, threads=threads, refine=refine,
                  origins_outside=True, repair=True)
        shift = -fr.t_start   # local t = world t + t_start
        T = _ray_sums(n, s.ray, s.t_enter, s.t_exit, shift)
        cr = s.crossings
        sig = _signatures(n, cr.ray, face_of[cr.patch], cr.kind.astype(np.int64))
        bad = np.zeros(n, bool)
        bad[s.inconsistent] = True
        sig[bad] = -1   # an inconsistent ray never matches a consistent one
        o_used = o + s.nudge
        err = _crossing_errors(cp, cr.patch, cr.u, cr.v, cr.t, cr.t_lo, cr.t_hi, cr.normal,
                               o_used, np.ascontiguousarray(dd), cr.ray, config.bits,
                               newton_rel, cos_floor)
        bounds = _ray_bounds(n, cr.ray, cr.t, err, shift)
        return _Cast(T, sig, bad, bounds, int(np.unique(s.inconsistent).size), s.repaired,
                     len(cr))

    return cast


# ---------------------------------------------------------------------------------------
# The adaptive quadrature


@dataclass
class QuadratureResult:
    """Moments of one solid in its ray frame, with error bounds per term.

    Attributes
    ----------
    moments : (10,) float
        In the order of :data:`MOMENTS`, about the frame's centre.
    errors : dict of str -> (10,) float
        Bounds per budget term ('quadrature', 'fixed_point', 'result_size', 'newton',
        'inconsistent').
    rays, cells, rounds, inconsistent, repaired : int
    converged : bool
        The quadrature estimate met its share of the tolerance.
    """

    moments: np.ndarray
    errors: dict
    rays: int
    cells: int
    rounds: int
    inconsistent: int
    repaired: int
    converged: bool
    max_level: int
    leaves: tuple = ()
    leaf_values: np.ndarray = None
    leaf_errors: np.ndarray = None


def _gauss(n):
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1.0), 0.5 * w


def integrate_rays(cast, frame: RayFrame, tolerance: float, *, volume_only=False,
                   gauss_points=GAUSS_POINTS, max_rays=None, progress=None) -> QuadratureResult:
    """Adaptive quadtree quadrature of the ray integrals over the projection plane.

    Parameters
    ----------
    cast : callable
        ``cast(a (n,), b (n,)) -> _Cast``-like object with ``T (n, 3)`` (span sums of
        1, t, t^2, t from ``frame``'s centre plane), ``sig (n,)`` int structure
        signatures, ``bad (n,)`` bool, ``bounds (n, 3, 3)`` per-ray error integrands, and
        counts ``inconsistent``, ``repaired``.
    frame : RayFrame
    tolerance : float
        Relative tolerance (see the module's docstring); the quadrature aims at
        ``QUADRATURE_SHARE * tolerance``.
    volume_only : bool
        Control only the volume's error (the other moments are still returned).
    gauss_points : int
    max_rays : int, optional
        Stop refining past this many rays (the result then says ``converged=False``).
    progress : callable, optional
        ``progress(rays, estimate / target)`` after every round.

    Returns
    -------
    QuadratureResult
    """
    n = int(gauss_points)
    gx, gw = _gauss(n)
    px = np.repeat(gx, n)
    py = np.tile(gx, n)
    pw = np.repeat(gw, n) * np.tile(gw, n)
    span = frame.hi - frame.lo
    # Base grid: about square cells, BASE_CELLS of them
    aspect = span[0] / span[1]
    nb = tolerances.MASSPROPS_BASE_CELLS
    nx = max(1, int(round(math.sqrt(nb * aspect))))
    ny = max(1, int(round(nb / nx)))
    max_level = tolerances.MASSPROPS_MAX_LEVEL
    # levels below the base grid at which a cell is 2**-STRUCTURE_LEVELS of the plane
    struct_level = tolerances.MASSPROPS_STRUCTURE_LEVELS - int(round(math.log2(max(nx, ny))))
    if max_rays is None:
        max_rays = tolerances.MASSPROPS_MAX_RAYS
    chord = frame.t_hi - frame.t_lo
    # Per-ray bound for an inconsistent ray: its whole box chord, at |t| <= tmax (t about c)
    tmax = max(abs(frame.t_hi), abs(frame.t_lo))

    # Cell store
    lvl_l, ci_l, cj_l = [], [], []
    Q_l, B_l, uni_l, sig_l, badb_l = [], [], [], [], []
    counts = {"rays": 0, "inconsistent": 0, "repaired": 0}

    corner_sig = {}
    top = max_level + 1
    kmul = (max(nx, ny) << top) + 1

    def evaluate(lvl, ci, cj):
        """Evaluate cells (k,) arrays; returns their indices in the store.

        Besides its Gauss rays a cell casts its four corners (shared with neighbours,
        cast once): a straight edge or silhouette that crosses a cell separates its
        corners, so it cannot hide between the Gauss points.
        """
        k = lvl.shape[0]
        if k == 0:
            return np.zeros(0, np.int64)
        ha = span[0] / (nx * 2.0 ** lvl)
        hb = span[1] / (ny * 2.0 ** lvl)
        a = (frame.lo[0] + (ci[:, None] + px[None, :]) * ha[:, None]).ravel()
        b = (frame.lo[1] + (cj[:, None] + py[None, :]) * hb[:, None]).ravel()
        sh = (top - lvl)[:, None]
        gi = ((ci[:, None] + np.array([0, 1, 0, 1])[None]) << sh)
        gj = ((cj[:, None] + np.array([0, 0, 1, 1])[None]) << sh)
        keys = gi * kmul + gj
        new = np.unique(keys.ravel())
        new = np.array([x for x in new.tolist() if x not in corner_sig], np.int64)
        ca = frame.lo[0] + (new // kmul) * (span[0] / (nx * 2.0 ** top))
        cb = frame.lo[1] + (new % kmul) * (span[1] / (ny * 2.0 ** top))
        res = cast(np.concatenate([a, ca]), np.concatenate([b, cb]))
        m = a.shape[0]
        for key, sg in zip(new.tolist(), res.sig[m:].tolist()):
            corner_sig[key] = sg
        csig = np.array([corner_sig[x] for x in keys.ravel().tolist()], np.int64).reshape(k, 4)
        counts["rays"] += a.shape[0] + new.shape[0]
        counts["inconsistent"] += res.inconsistent
        counts["repaired"] += res.repaired
        res.T, res.sig, res.bad, res.bounds = (res.T[:m], res.sig[:m], res.bad[:m],
                                               res.bounds[:m])
        w = (np.outer(ha * hb, pw)).ravel()
        rows = _moment_rows(a, b, res.T) * w[:, None]
        Q = rows.reshape(k, n * n, 10).sum(axis=1)
        # Error integrands: 3 chip/Newton terms, then the inconsistent-ray term
        B = np.empty((k, 4, 10))
        for j in range(3):
            B[:, j] = (_bound_rows(a, b, res.bounds[:, j]) * w[:, None]).reshape(k, n * n, 10).sum(axis=1)
        Dbad = np.column_stack([np.full(a.shape[0], chord), np.full(a.shape[0], chord * tmax),
                                np.full(a.shape[0], chord * tmax * tmax)])
        Dbad *= res.bad[:, None]
        B[:, 3] = (_bound_rows(a, b, Dbad) * w[:, None]).reshape(k, n * n, 10).sum(axis=1)
        sig = res.sig.reshape(k, n * n)
        uni = np.all(sig == sig[:, :1], axis=1) & np.all(csig == sig[:, :1], axis=1)
        start = sum(x.shape[0] for x in lvl_l)
        lvl_l.append(lvl)
        ci_l.append(ci)
        cj_l.append(cj)
        Q_l.append(Q)
        B_l.append(B)
        uni_l.append(uni)
        sig_l.append(sig[:, 0].copy())
        badb_l.append(B[:, 3])
        return np.arange(start, start + k)

    def cat(lst):
        return np.concatenate(lst) if len(lst) > 1 else lst[0]

    # Round 0: base cells
    I, J = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    frontier = evaluate(np.zeros(nx * ny, np.int64), I.ravel(), J.ravel())
    Q0 = Q_l[0].sum(axis=0)
    scale = _moment_scales(Q0, frame, volume_only)
    target = tolerances.MASSPROPS_QUADRATURE_SHARE * tolerance

    # Leaves: cell id, children ids (4,), error (10,), value (10,)
    leaf_cell = np.zeros(0, np.int64)
    leaf_kids = np.zeros((0, 4), np.int64)
    leaf_err = np.zeros((0, 10))
    leaf_val = np.zeros((0, 10))
    leaf_force = np.zeros(0, bool)
    rounds = 0
    converged = False
    deepest = 0
    while True:
        rounds += 1
        # Test the frontier: evaluate its children
        L = cat(lvl_l)[frontier]
        CI = cat(ci_l)[frontier]
        CJ = cat(cj_l)[frontier]
        kl = np.repeat(L + 1, 4)
        kI = (2 * CI[:, None] + np.array([0, 0, 1, 1])[None]).ravel()
        kJ = (2 * CJ[:, None] + np.array([0, 1, 0, 1])[None]).ravel()
        kids = evaluate(kl, kI, kJ).reshape(-1, 4)
        deepest = max(deepest, int(L.max()) + 1)
        Qall = cat(Q_l)
        Ball = cat(B_l)
        uni = cat(uni_l)
        sig0 = cat(sig_l)
        val = Qall[kids].sum(axis=1)
        err = np.abs(Qall[frontier] - val)
        # inconsistent rays in the children (the values used) are charged to the cell
        err = err + Ball[kids, 3].sum(axis=1)
        same = uni[frontier] & np.all(uni[kids], axis=1) & np.all(
            sig0[kids] == sig0[frontier][:, None], axis=1)
        force = ~same & (L + 1 < struct_level)
        leaf_cell = np.concatenate([leaf_cell, frontier])
        leaf_kids = np.concatenate([leaf_kids, kids])
        leaf_err = np.concatenate([leaf_err, err])
        leaf_val = np.concatenate([leaf_val, val])
        leaf_force = np.concatenate([leaf_force, force])
        # Scaled errors and the greedy choice
        s = (leaf_err / scale).max(axis=1)
        total = s.sum()
        if progress is not None:
            progress(counts["rays"], total / target if target > 0 else 0.0)
        lv = cat(lvl_l)[leaf_cell]
        can = lv + 2 <= max_level
        split = leaf_force & can
        if total <= target and not split.any():
            converged = True
            break
        if total > target:
            rest = np.where(split, 0.0, s)
            order = np.lexsort((leaf_cell, -rest))   # largest first, ties by cell id
            cum = rest.sum() - np.cumsum(rest[order])
            # split the largest until what remains is at most half the target
            need = np.searchsorted(-cum, -0.5 * target, side="left") + 1
            pick = order[:need]
            split[pick[can[pick]]] = True
        if not split.any():
            break
        if counts["rays"] + int(split.sum()) * 4 * 4 * n * n > max_rays:
            break
        frontier = leaf_kids[split].ravel()
        keep = ~split
        leaf_cell, leaf_kids = leaf_cell[keep], leaf_kids[keep]
        leaf_err, leaf_val, leaf_force = leaf_err[keep], leaf_val[keep], leaf_force[keep]
    Ball = cat(B_l)
    order = np.argsort(leaf_cell, kind="stable")  # fixed reduction order
    moments = leaf_val[order].sum(axis=0)
    errors = {
        "quadrature": leaf_err[order].sum(axis=0) - Ball[leaf_kids[order], 3].sum(axis=(0, 1)),
        "fixed_point": Ball[leaf_kids[order], 0].sum(axis=(0, 1)),
        "result_size": Ball[leaf_kids[order], 1].sum(axis=(0, 1)),
        "newton": Ball[leaf_kids[order], 2].sum(axis=(0, 1)),
        "inconsistent": Ball[leaf_kids[order], 3].sum(axis=(0, 1)),
    }
    errors["quadrature"] = np.maximum(errors["quadrature"], 0.0)
    lc = leaf_cell[order]
    leaves = (cat(lvl_l)[lc], cat(ci_l)[lc], cat(cj_l)[lc], nx, ny)
    return QuadratureResult(moments, errors, counts["rays"], leaf_cell.shape[0], rounds,
                            counts["inconsistent"], counts["repaired"], converged, deepest,
                            leaves, leaf_val[order], leaf_err[order])


def _moment_scales(Q, frame: RayFrame, volume_only: bool) -> np.ndarray:
    """(10,) float: what each moment's error is measured against (see the docstring)."""
    diag = frame.diag
    box_vol = float(np.prod(frame.hi - frame.lo)) * (frame.t_hi - frame.t_lo)
    V = max(float(Q[0]), tolerances.MASSPROPS_MIN_VOLUME_REL * box_vol, np.finfo(float).tiny)
    if volume_only:
        s = np.full(10, np.inf)
        s[0] = V
        return s
    y = Q[1:4] / V
    M2 = np.array([[Q[4], Q[7], Q[8]], [Q[7], Q[5], Q[9]], [Q[8], Q[9], Q[6]]])
    C = M2 - V * np.outer(y, y)
    I = np.trace(C) * np.eye(3) - C
    imax = max(float(np.linalg.eigvalsh(I).max()), tolerances.MASSPROPS_MIN_VOLUME_REL * V * diag ** 2)
    s1 = min(V * diag, imax / max(2.0 * float(np.linalg.norm(y)), np.finfo(float).tiny))
    return np.array([V, s1, s1, s1, imax, imax, imax, imax, imax, imax])


# ---------------------------------------------------------------------------------------
# From moments to mass properties


def moments_to_properties(m, frame: RayFrame, density=1.0, dm=None):
    """Volume, centre of mass and inertia (global axes, about the centre of mass).

    Parameters
    ----------
    m : (10,) float
        Moments in the ray frame about ``frame.center`` (order :data:`MOMENTS`).
    frame : RayFrame
    density : float
    dm : (10,) float, optional
        Absolute error bounds of ``m``; propagated to first order (with absolute values).

    Returns
    -------
    dict with volume, mass, center_of_mass (3,), inertia (3, 3), and, with ``dm``,
    the bounds volume_err, com_err (Euclidean), inertia_err (Frobenius, about the centre
    of mass, times density).
    """
    m = np.asarray(m, float)
    V = m[0]
    R = frame.axes.T   # columns e1, e2, d: x - c = R y
    y = m[1:4] / V if V != 0 else np.zeros(3)
    M2 = np.array([[m[4], m[7], m[8]], [m[7], m[5], m[9]], [m[8], m[9], m[6]]])
    C = M2 - V * np.outer(y, y)
    I_loc = np.trace(C) * np.eye(3) - C
    I = density * (R @ I_loc @ R.T)
    I = 0.5 * (I + I.T)
    out = {"volume": float(V), "mass": float(density * V),
           "center_of_mass": frame.center + R @ y, "inertia": I}
    if dm is not None:
        dm = np.abs(np.asarray(dm, float))
        dV = dm[0]
        Va = abs(V) if V != 0 else np.inf
        dy = (dm[1:4] + np.abs(y) * dV) / Va
        dM2 = np.array([[dm[4], dm[7], dm[8]], [dm[7], dm[5], dm[9]], [dm[8], dm[9], dm[6]]])
        ay = np.abs(y)
        dC = dM2 + dV * np.outer(ay, ay) + abs(V) * (np.outer(dy, ay) + np.outer(ay, dy)
                                                       + np.outer(dy, dy))
        dI = np.trace(dC) * np.eye(3) + dC
        out.update(volume_err=float(dV), com_err=float(np.linalg.norm(dy)),
                   inertia_err=float(density * np.linalg.norm(dI)))
    return out


# ---------------------------------------------------------------------------------------
# Results


@dataclass
class SolidProperties:
    """Mass properties of one solid (or of the total).

    Attributes
    ----------
    name : str
    volume, mass : float
    center_of_mass : (3,) float
    inertia : (3, 3) float
        About the centre of mass, global axes, OCCT's convention: diagonal
        ``int (y^2 + z^2) dm``, off-diagonal ``-int xy dm`` ... (times density).
    principal_moments : (3,) float
        Ascending eigenvalues of ``inertia``.
    principal_axes : (3, 3) float
        Columns: the unit axes of the principal moments.
    error_estimate : dict
        'volume' (absolute), 'center_of_mass' (Euclidean), 'inertia' (Frobenius), the
        totals; 'terms': per budget term the same three.
    rays, patches, inconsistent_rays, repaired_rays : int
    seconds : float
    converged : bool
    """

    name: str
    volume: float
    mass: float
    center_of_mass: np.ndarray
    inertia: np.ndarray
    principal_moments: np.ndarray
    principal_axes: np.ndarray
    error_estimate: dict
    rays: int = 0
    patches: int = 0
    inconsistent_rays: int = 0
    repaired_rays: int = 0
    seconds: float = 0.0
    converged: bool = True
    cells: int = 0
    max_level: int = 0

    def as_dict(self) -> dict:
        """The JSON form (docs/massprops.md)."""
        ee = self.error_estimate
        return {
            "name": self.name, "volume": self.volume, "mass": self.mass,
            "center_of_mass": [float(x) for x in self.center_of_mass],
            "inertia": [[float(x) for x in row] for row in self.inertia],
            "principal_moments": [float(x) for x in self.principal_moments],
            "principal_axes": [[float(x) for x in row] for row in self.principal_axes],
            "error_estimate": {"volume": ee["volume"], "center_of_mass": ee["center_of_mass"],
                               "inertia": ee["inertia"], "terms": ee["terms"]},
            "rays": self.rays, "patches": self.patches,
            "inconsistent_rays": self.inconsistent_rays, "repaired_rays": self.repaired_rays,
            "converged": self.converged, "seconds": self.seconds,
        }


@dataclass
class MassProperties:
    """Per-solid and total mass properties of a model.

    Attributes
    ----------
    solids : list of SolidProperties
    total : SolidProperties
    unit : str
        Length unit ('mm' for STEP input; the caller's unit for arrays).
    tolerance, density : float
    seconds : float
        Wall time of the computation (import excluded).
    file : str or None
    direction : (3,) float
    config : KernelConfig
    warnings : list of str
    """

    solids: list
    total: SolidProperties
    unit: str
    tolerance: float
    density: float
    seconds: float
    file: str | None = None
    direction: np.ndarray = field(default_factory=lambda: DIRECTION.copy())
    config: KernelConfig | None = None
    warnings: list = field(default_factory=list)
    import_seconds: float = 0.0

    def as_dict(self) -> dict:
        return {"file": self.file, "unit": self.unit, "tolerance": self.tolerance,
                "density": self.density, "seconds": self.seconds,
                "direction": [float(x) for x in self.direction],
                "solids": [s.as_dict() for s in self.solids], "total": self.total.as_dict(),
                "warnings": list(self.warnings)}


_TERMS = ("quadrature", "fixed_point", "result_size", "newton", "fit", "inconsistent")


def _counted_terms(refine: bool):
    if refine:
        return ("quadrature", "newton", "fit", "inconsistent")
    return ("quadrature", "fixed_point", "result_size", "fit", "inconsistent")


def _principal(I):
    w, v = np.linalg.eigh(0.5 * (I + I.T))
    return w, v


def _solid_result(name, m, errors, frame, density, refine, **counts) -> SolidProperties:
    props = moments_to_properties(m, frame, density)
    terms = {}
    for k, dm in errors.items():
        e = moments_to_properties(m, frame, density, dm)
        terms[k] = {"volume": e["volume_err"], "center_of_mass": e["com_err"],
                    "inertia": e["inertia_err"]}
    tot_dm = sum(errors[k] for k in _counted_terms(refine))
    e = moments_to_properties(m, frame, density, tot_dm)
    ee = {"volume": e["volume_err"], "center_of_mass": e["com_err"],
          "inertia": e["inertia_err"], "terms": terms,
          "counted": list(_counted_terms(refine))}
    w, v = _principal(props["inertia"])
    return SolidProperties(name, props["volume"], props["mass"], props["center_of_mass"],
                           props["inertia"], w, v, ee, **counts)


# ---------------------------------------------------------------------------------------
# Fit term


def _face_fit_bounds(patches: PatchSet, fit_error_of_face, frame: RayFrame):
    """(10,) float: moment bounds from the CAD fit: per face, area x fit error x |y|^k.

    Area is the patches' (which cover the face's whole (u, v) box, so it bounds the
    trimmed face's); |a|, |b|, |t| are the largest over the face's control points.
    """
    cp = patches.control_points
    if cp.shape[0] == 0:
        return np.zeros(10)
    g, w = _gauss(4)
    P = cp.shape[0]
    # 4 x 4 Gauss rule on every patch's tensor grid
    _, Su, Sv = grid_derivatives(cp, g, g)
    area = (np.linalg.norm(np.cross(Su, Sv), axis=-1) * np.outer(w, w)).reshape(P, 16).sum(axis=1)
    err = np.asarray([fit_error_of_face(f) for f in patches.face], float)
    loc = np.abs((cp.reshape(P, 16, 3) - frame.center) @ frame.axes.T)
    ext = loc.max(axis=1)            # (P, 3): max |a|, |b|, |t| about c
    ta = ext[:, 2]
    dA = area * err
    A, B = ext[:, 0], ext[:, 1]
    rows = np.column_stack([dA, A * dA, B * dA, ta * dA, A * A * dA, B * B * dA, ta * ta * dA,
                            A * B * dA, A * ta * dA, B * ta * dA])
    return rows.sum(axis=0)


# ---------------------------------------------------------------------------------------
# Sources


def _prepare(source, solid=None):
    """(list of (name, spans source, PatchSet, fit-error-of-face), unit, file, warnings, import s)."""
    from_path = isinstance(source, (str, os.PathLike))
    warnings = []
    file = None
    import_s = 0.0
    if from_path:
        from .cad_import import load_step
        t0 = time.perf_counter()
        source = load_step(source)
        import_s = time.perf_counter() - t0
    if hasattr(source, "patches") and hasattr(source, "solids") and hasattr(source, "solid_model"):
        model = source
        file = getattr(model, "path", None)
        warnings += list(getattr(model, "warnings", []))
        names = [s.name for s in model.solids]
        idx = _select(names, solid, [getattr(s, "path", s.name) for s in model.solids])
        out = []
        for i in idx:
            sm = model.solid_model(i)
            fe = [f.fit_error for f in sm.faces]
            out.append((names[i], sm, sm.patches,
                        (lambda f, fe=fe: fe[f] if f >= 0 else 0.0)))
        return out, getattr(model, "unit", "mm"), file, warnings, import_s
    if isinstance(source, PatchSet):
        ps = source
    else:
        ps = PatchSet.from_patches(check_patches(source))
    if len(ps) == 0:
        raise ValueError("no patches")
    ns = ps.n_solids
    names = [f"solid{i}" for i in range(ns)]
    idx = _select(names, solid, names)
    out = []
    for i in idx:
        sub = ps.subset(ps.solid == i)
        sub = PatchSet(sub.control_points, np.zeros(len(sub), np.int64), sub.face, sub.sign,
                       sub.param_map)
        out.append((names[i], sub, sub, lambda f: 0.0))
    return out, "", file, warnings, import_s


def _select(names, wanted, paths):
    if wanted is None:
        return list(range(len(names)))
    if isinstance(wanted, (int, np.integer)):
        if not 0 <= wanted < len(names):
            raise ValueError(f"no solid {wanted}: the model has {len(names)}")
        return [int(wanted)]
    hit = [i for i, (n, p) in enumerate(zip(names, paths)) if wanted in (n, p)]
    if not hit:
        raise ValueError(f"no solid named {wanted!r}; solids: {', '.join(names)}")
    return hit


def _check_positive(name, x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None
    if not (math.isfinite(x) and x > 0.0):
        raise ValueError(f"{name} must be positive and finite, got {x!r}")
    return x


# ---------------------------------------------------------------------------------------
# The entry point


def mass_properties(source, tolerance=1e-6, density=1.0, *, volume_only=False, solid=None,
                    config: KernelConfig | None = None, refine=True, threads=None,
                    max_rays=None, progress=None) -> MassProperties:
    """Mass properties of solids by adaptive ray casting.

    Parameters
    ----------
    source : str, os.PathLike, Model, PatchSet or (P, 4, 4, 3) float
        A STEP path (imported with :func:`solidray.cad_import.load_step`); a model from
        it; a PatchSet; or the control points of one closed, outward-oriented, untrimmed
        patch solid.
    tolerance : float
        Relative target of the error estimate (module docstring): volume within
        ``tolerance * V``, centre of mass within ``tolerance * diag``, inertia within
        ``tolerance * I_max``, per solid.
    density : float
        Mass per unit volume (mass and inertia scale with it).
    volume_only : bool
        Refine for the volume alone (centre and inertia are still reported, with their
        larger error estimates).
    solid : str or int, optional
        Only this solid (name, assembly path or index).
    config : KernelConfig, optional
        Default :func:`kernel_config` of the tolerance.
    refine : bool
        Newton-polish crossings (see :func:`solidray.grouping.spans`).
    threads : int, optional
        Kernel threads (default: all cores); the result does not depend on it.
    max_rays : int, optional
        Ray budget per solid (default ``MASSPROPS_MAX_RAYS``).
    progress : callable, optional
        ``progress(fraction_done, text)``.

    Returns
    -------
    MassProperties
    """
    tolerance = _check_positive("tolerance", tolerance)
    density = _check_positive("density", density)
    t_start = time.perf_counter()
    parts, unit, file, warnings, import_s = _prepare(source, solid)
    t_start = time.perf_counter()
    cfg = kernel_config(tolerance, refine=refine) if config is None else config
    results = []
    all_m = []
    n_parts = len(parts)
    for k, (name, src, ps, fit_of) in enumerate(parts):
        t0 = time.perf_counter()
        frame = ray_frame(ps.control_points)
        one = _Solid1(src, ps, frame, build_bvh(ps.control_points))
        cast = _make_caster(one, cfg, refine, threads)
        prog = None
        if progress is not None:
            def prog(rays, ratio, k=k, name=name):
                done = 0.0 if ratio <= 0 else min(1.0, max(0.0, 1.0 - math.log10(max(ratio, 1.0)) / 6.0))
                progress((k + done) / n_parts, f"{name}: {rays} rays, error/target {ratio:.3g}")
        q = integrate_rays(cast, frame, tolerance, volume_only=volume_only, max_rays=max_rays,
                           progress=prog)
        errors = dict(q.errors)
        errors["fit"] = _face_fit_bounds(ps, fit_of, frame)
        if not q.converged:
            warnings.append(f"{name}: the quadrature stopped at {q.rays} rays before its error "
                            f"estimate met the tolerance")
        res = _solid_result(name, q.moments, errors, frame, density, refine, rays=q.rays,
                            patches=len(ps), inconsistent_rays=q.inconsistent,
                            repaired_rays=q.repaired, seconds=time.perf_counter() - t0,
                            converged=q.converged, cells=q.cells, max_level=q.max_level)
        results.append(res)
        all_m.append((q.moments, errors, frame))
    total = _total(results, all_m, density, refine)
    seconds = time.perf_counter() - t_start
    total.seconds = seconds
    if progress is not None:
        progress(1.0, "done")
    return MassProperties(results, total, unit, tolerance, density, seconds, file,
                          DIRECTION.copy(), cfg, warnings, import_s)


def _to_global(m, frame: RayFrame):
    """(V, first (3,), second (3, 3)) about the origin... about a common point, exactly."""
    R = frame.axes.T
    V = m[0]
    f = R @ m[1:4]
    M2 = np.array([[m[4], m[7], m[8]], [m[7], m[5], m[9]], [m[8], m[9], m[6]]])
    S = R @ M2 @ R.T
    return V, f, S


def _total(results, all_m, density, refine) -> SolidProperties:
    if len(results) == 1:
        r = results[0]
        return SolidProperties("total", r.volume, r.mass, r.center_of_mass.copy(),
                               r.inertia.copy(), r.principal_moments.copy(),
                               r.principal_axes.copy(), r.error_estimate, r.rays, r.patches,
                               r.inconsistent_rays, r.repaired_rays, r.seconds, r.converged,
                               r.cells, r.max_level)
    # Shift every solid's moments to a common point (the first solid's centre) exactly
    p0 = all_m[0][2].center
    V = 0.0
    F = np.zeros(3)
    S = np.zeros((3, 3))
    for m, _, fr in all_m:
        v, f, s = _to_global(m, fr)
        dc = fr.center - p0
        V += v
        F += f + v * dc
        S += s + np.outer(f, dc) + np.outer(dc, f) + v * np.outer(dc, dc)
    y = F / V
    C = S - V * np.outer(y, y)
    I = density * (np.trace(C) * np.eye(3) - C)
    I = 0.5 * (I + I.T)
    # Error bounds: totals add (volume), and are combined by mass weights (centre) and
    # parallel-axis terms (inertia), first order with absolute values
    com = p0 + y
    ev = sum(r.error_estimate["volume"] for r in results)
    ec = sum(r.volume * r.error_estimate["center_of_mass"]
             + np.linalg.norm(r.center_of_mass - com) * r.error_estimate["volume"]
             for r in results) / V
    ei = 0.0
    for r in results:
        dcm = np.linalg.norm(r.center_of_mass - com)
        ei += r.error_estimate["inertia"] + density * (
            2.0 * r.volume * dcm * (r.error_estimate["center_of_mass"] + ec)
            + 2.0 * dcm ** 2 * r.error_estimate["volume"])
    terms = {}
    for k in results[0].error_estimate["terms"]:
        terms[k] = {q: float(sum(r.error_estimate["terms"][k][q] for r in results))
                    for q in ("volume", "center_of_mass", "inertia")}
    ee = {"volume": float(ev), "center_of_mass": float(ec), "inertia": float(ei),
          "terms": terms, "counted": results[0].error_estimate["counted"]}
    w, v = _principal(I)
    return SolidProperties("total", float(V), float(density * V), com, I, w, v, ee,
                           sum(r.rays for r in results), sum(r.patches for r in results),
                           sum(r.inconsistent_rays for r in results),
                           sum(r.repaired_rays for r in results), 0.0,
                           all(r.converged for r in results),
                           sum(r.cells for r in results), max(r.max_level for r in results))


# ---------------------------------------------------------------------------------------
# Command line: solidray massprops


class _Progress:
    """A one-line progress bar on stderr, only when stderr is a terminal."""

    def __init__(self, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.on = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.shown = False

    def __call__(self, fraction, text):
        if not self.on:
            return
        n = int(round(30 * max(0.0, min(1.0, fraction))))
        self.stream.write(f"\r[{'#' * n}{'.' * (30 - n)}] {text[:_ROUND_WIDTH]:<{_ROUND_WIDTH}}")
        self.stream.flush()
        self.shown = True

    def close(self):
        if self.shown:
            self.stream.write("\r" + " " * (34 + _ROUND_WIDTH) + "\r")
            self.stream.flush()


def _positive_float(text):
    import argparse
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(x) and x > 0.0):
        raise argparse.ArgumentTypeError(f"must be positive and finite, got {text!r}")
    return x


def add_arguments(parser) -> None:
    parser.add_argument("file", help="STEP file")
    parser.add_argument("--tolerance", type=_positive_float, default=1e-6,
                        help="relative error target (volume x V, centre x bbox diagonal, "
                             "inertia x largest principal moment; default 1e-6)")
    parser.add_argument("--density", type=_positive_float, default=1.0,
                        help="mass per unit volume (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.add_argument("--compare", action="store_true",
                        help="also compute OCCT's values (BRepGProp) and the relative errors")
    parser.add_argument("--volume-only", action="store_true",
                        help="refine for the volume only")
    parser.add_argument("--solid", metavar="NAME", help="only this solid (name or path)")
    parser.add_argument("--max-rays", type=int, default=None, metavar="N",
                        help="ray budget per solid (default %d); past it the result is "
                             "reported as not converged" % tolerances.MASSPROPS_MAX_RAYS)
    parser.add_argument("--threads", type=int, default=None, help=argparse_suppress())


def argparse_suppress():
    import argparse
    return argparse.SUPPRESS


def occt_reference(model, names, density=1.0, selected=None):
    """OCCT's values per selected solid and in total (cad_import.occt_mass_properties),
    in the same form as :class:`SolidProperties` (times density), plus seconds."""
    from .cad_import import occt_mass_properties
    t0 = time.perf_counter()
    idx = list(range(len(model.solids))) if selected is None else selected
    out = []
    for i in idx:
        o = occt_mass_properties(model, i)
        out.append(o)
    # total: combine exactly about the first centre of mass
    V = sum(o["volume"] for o in out)
    com = sum(o["volume"] * o["center_of_mass"] for o in out) / V
    I = np.zeros((3, 3))
    for o in out:
        r = o["center_of_mass"] - com
        I += o["inertia"] + o["volume"] * (np.dot(r, r) * np.eye(3) - np.outer(r, r))
    total = {"volume": V, "center_of_mass": com, "inertia": I}
    res = []
    for o in out + [total]:
        res.append({"volume": o["volume"], "mass": density * o["volume"],
                    "center_of_mass": np.asarray(o["center_of_mass"]),
                    "inertia": density * np.asarray(o["inertia"]),
                    "principal_moments": np.linalg.eigvalsh(density * np.asarray(o["inertia"]))})
    return res, time.perf_counter() - t0


def relative_errors(p: SolidProperties, ref: dict, diag: float) -> dict:
    """Relative errors against a reference: volume / V, centre / diag, inertia (Frobenius)
    / largest principal moment, principal moments / largest."""
    lmax = float(np.max(np.abs(ref["principal_moments"])))
    return {"volume": abs(p.volume - ref["volume"]) / abs(ref["volume"]),
            "center_of_mass": float(np.linalg.norm(p.center_of_mass - ref["center_of_mass"])) / diag,
            "inertia": float(np.linalg.norm(p.inertia - ref["inertia"])) / lmax,
            "principal_moments": float(np.max(np.abs(np.sort(p.principal_moments)
                                                     - np.sort(ref["principal_moments"])))) / lmax}


def _ref_dict(r):
    return {"volume": r["volume"], "mass": r["mass"],
            "center_of_mass": [float(x) for x in r["center_of_mass"]],
            "inertia": [[float(x) for x in row] for row in r["inertia"]],
            "principal_moments": [float(x) for x in r["principal_moments"]]}


def run(args) -> int:
    import json
    from .cad_import import load_step
    tol = _check_positive("tolerance", args.tolerance)
    rho = _check_positive("density", args.density)
    t0 = time.perf_counter()
    model = load_step(args.file)
    t_import = time.perf_counter() - t0
    bar = _Progress()
    try:
        max_rays = getattr(args, "max_rays", None)
        if max_rays is not None and max_rays < 1:
            raise ValueError(f"--max-rays must be a positive integer, got {max_rays}")
        mp = mass_properties(model, tol, rho, volume_only=args.volume_only, solid=args.solid,
                             threads=getattr(args, "threads", None), max_rays=max_rays,
                             progress=bar)
    finally:
        bar.close()
    mp.import_seconds = t_import
    diag = model.length_scale
    ref = None
    if args.compare:
        names = [s.name for s in model.solids]
        sel = _select(names, args.solid, [s.path for s in model.solids])
        ref, ref_s = occt_reference(model, names, rho, sel)
    if args.json:
        doc = mp.as_dict()
        doc["file"] = os.fspath(args.file)
        doc["import_seconds"] = t_import
        if ref is not None:
            doc["reference_seconds"] = ref_s
            for s, r, p in zip(doc["solids"] + [doc["total"]], ref, mp.solids + [mp.total]):
                s["reference"] = _ref_dict(r)
                s["relative_error"] = relative_errors(p, r, diag)
        print(json.dumps(doc, indent=1))
        return 0
    print(_table(mp, model, ref, diag, t_import, ref_s if ref is not None else None))
    return 0


def _fmt3(v):
    return "(" + ", ".join(f"{x:.9g}" for x in v) + ")"


def _table(mp: MassProperties, model, ref, diag, t_import, ref_s) -> str:
    u = mp.unit
    lines = [f"{model.path}: lengths in {u} (file unit {model.file_unit}), density {mp.density:g} "
             f"(mass unit: density x {u}^3), tolerance {mp.tolerance:g}",
             f"rays along {_fmt3(mp.direction)}; chip L={mp.config.bits}, D={mp.config.max_depth}; "
             f"inertia about the centre of mass, global axes, diag int(y2+z2) dm, "
             f"off-diag -int xy dm"]
    rows = mp.solids + ([mp.total] if len(mp.solids) > 1 else [])
    refs = ref if ref is not None else [None] * (len(mp.solids) + 1)
    if ref is not None and len(mp.solids) == 1:
        refs = [ref[0]]
    for k, p in enumerate(rows):
        r = refs[k] if k < len(mp.solids) else (ref[-1] if ref is not None else None)
        ee = p.error_estimate
        lines.append("")
        lines.append(f"{p.name}:" + ("" if p.converged else "  (NOT CONVERGED: see warnings)"))
        lines.append(f"  volume            {p.volume:.12g} {u}^3   +- {ee['volume']:.2g}")
        lines.append(f"  mass              {p.mass:.12g}")
        lines.append(f"  centre of mass    {_fmt3(p.center_of_mass)} {u}   +- {ee['center_of_mass']:.2g}")
        lines.append(f"  inertia           {_fmt3(p.inertia[0])}   +- {ee['inertia']:.2g} (Frobenius)")
        lines.append(f"                    {_fmt3(p.inertia[1])}")
        lines.append(f"                    {_fmt3(p.inertia[2])}")
        lines.append(f"  principal moments {_fmt3(p.principal_moments)}")
        for i in range(3):
            lines.append(f"    axis {i + 1}          {_fmt3(p.principal_axes[:, i])}")
        lines.append(f"  rays {p.rays}, patches {p.patches}, inconsistent rays {p.inconsistent_rays} "
                     f"(repaired {p.repaired_rays}), quadtree cells {p.cells}")
        terms = ee["terms"]
        lines.append("  error budget      " + "  ".join(
            f"{t}{'' if t in ee['counted'] else '*'}: V {terms[t]['volume']:.1e}"
            for t in _TERMS if t in terms))
        if r is not None:
            re = relative_errors(p, r, diag)
            lines.append(f"  OCCT              volume {r['volume']:.12g}, centre {_fmt3(r['center_of_mass'])}")
            lines.append(f"  relative error    volume {re['volume']:.2e}, centre {re['center_of_mass']:.2e} "
                         f"(of diag), inertia {re['inertia']:.2e}, principal {re['principal_moments']:.2e} "
                         f"(of largest moment)")
    lines.append("")
    lines.append("(* = reported for information, not counted: Newton replaces the chip's t)")
    tail = f"time: import {t_import:.2f} s, solidray {mp.seconds:.2f} s"
    if ref_s is not None:
        tail += f", OCCT BRepGProp {ref_s:.3f} s"
    lines.append(tail)
    lines += [f"warning: {w}" for w in mp.warnings]
    return "\n".join(lines)
