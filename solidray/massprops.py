"""Volume, centre of mass and inertia of solids by ray casting, to a requested tolerance.

The method
----------
All rays of a solid run in one generic direction: :data:`DIRECTION` (not along an axis or
an axis plane, so that no face of a typical CAD part is parallel to it), or, for a solid
with faces along it or a large surface it grazes, the candidate :func:`choose_direction`
picks.  Two more unit vectors ``e1, e2`` complete a right-handed orthonormal frame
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
square-root singularities at silhouettes (folds) and kinks where an edge projects, so a
plain rule converges like ``h^1.5`` there.  The plane (the projection of the solid's
control-point box) is covered by a quadtree of cells; each cell holds a tensor
Gauss-Legendre rule with ``GAUSS_POINTS`` squared rays.  A cell is tested by evaluating
its four children: the children's sum is the value used, and ``|Q_cell - sum
Q_children|`` (the parent rule's error) times ``MASSPROPS_CHILD_ERROR_FACTOR`` (what the
children's error is of it, at worst, asymptotically) is its estimate, plus a bound for
any inconsistent ray in it.  A new child whose own rays and corners all see one
structure, and that is at least ``2**-MASSPROPS_LAZY_LEVELS`` of the plane fine, is not
tested at once: it is a *lazy* leaf, valued by its own rule and charged
``MASSPROPS_LAZY_ERROR_FACTOR`` times that rule's difference from its corners-and-centre
rule (degree 3, so the difference measures the lower degree's error); it is tested (its
children cast) when the greedy refinement picks it.  A ray on its boundary that sees
another structure charges it as any leaf is charged (the share of its own rows' widest
gap), and while coarser than ``2**-MASSPROPS_UNMODELLED_LEVELS`` of the plane forces the
test.  Most of a quadtree's leaves lie beside a line of structure and see none of it:
they no longer cast children to confirm it (28% fewer rays over models/ at 1e-6).

*Kink and fold models* (:func:`_singular_corrections`).  A cell whose rays fall in two
structure groups (signatures: the faces crossed, in order, and how) is split into a
smooth part and one singular part ``g`` fitted to its 45 rays: a kink (the groups cross
the same number of faces, or one has an extra pair of different faces) is the difference
of the two groups' models of the ray sums switched on across the line where they meet
(T0 planes, whose difference places the line; T1 and T2, quadratic and cubic across plane
faces, fitted to those degrees where each group's rays pin them down: :func:`_fit_poly`);
a fold (one group has an extra pair of crossings of *one* face, which merge at the
silhouette) is ``sqrt(L_+)`` times models of the pair's means of t and t^2, with ``L`` a
model of the pair's squared length (smooth across the fold), all relative to the other
group's ray sums extended across the fold: quadratics where the groups' rays pin them
down (the fold then lies on a conic), else planes.  ``g`` is
integrated over the cell (:func:`_model_integral` for a line, :func:`_conic_integral` for
a conic), the rules integrate only ``f - g``: the value is
``int g + R(f - g)`` for both the cell's own rule and its children's, so the difference of
the two measures what the model leaves.  A model is used only if its line separates the
two groups' rays exactly and every fit is well posed; its own uncertainty (its integral's
change when its line moves by the fits' largest residual: the band no ray samples) is
added to the estimate.  A model on a conic is also charged its difference from the line
model's, for what no ray checks between them: a kink's conic bends and its fits are
extrapolated across it, and a fold's may be ended by a face none of the cell's rays
crosses (the cut of a half ellipsoid).  A fold is charged only where the footprint of
such a face reaches the cell (:func:`footprints`, :func:`_unseen_faces`).  A kink whose
side's rays cannot pin T0's curvature across its line (fewer than three rows across it,
:func:`_across_pinned`) is not modelled unless every face that side crosses is a plane
(:func:`_planar_side`).  Cells the models do not fit (three groups, a thin group) are left
to subdivision: split regardless while larger than ``2**-MASSPROPS_UNMODELLED_LEVELS``
of the plane and their whole content (area x the box's chord) exceeds the volume's
tolerance, since their parent-children difference can agree by accident; and their
estimate is at least 0.55 x the differences, in each child that sees more than one
structure, between its 3 x 3 rule and its corners-and-centre rule (a second comparison
on other points, which rarely agrees by the same accident).

*Hidden structure* (:func:`_hidden_structure`).  A leaf whose value rays do not see a
structure that one of its children's corner rays, or a finer neighbour's ray on its
boundary, sees (a hole between the rays, a silhouette clipping an empty cell) is charged
its area times the smallest chord difference between that ray and its value rays, and
split regardless, as an unmodelled cell is (that chord need not bound the chord inside).

Refinement is greedy and global: each round, the leaves whose scaled errors are largest
are split until the rest would be ``MASSPROPS_SPLIT_GOAL`` of what the budget allows;
leaves whose rays
(own and children's) do not all cross the same sequence of faces with the same entry/exit
pattern are split regardless while larger than ``2**-STRUCTURE_LEVELS`` of the plane
and their whole content (area x the box's chord) exceeds the volume's tolerance (this is
what catches a feature that the coarse rays straddle by luck; a coarse tolerance does not
need it).  All cells of a round are cast in one batch through one BVH.

Tolerance
---------
``tolerance`` is relative (default 1e-6): the estimated error of the volume is at most
``tolerance * V``, of the centre of mass at most ``tolerance * diag`` (the solid's box
diagonal), of the inertia tensor (Frobenius norm, which bounds every entry and every
principal moment) at most ``tolerance * I_max`` (the largest principal moment), V and I_max
from the first, coarse, pass.  The stopping test is on these propagated estimates (as
reported): the quadrature, Newton and inconsistent-ray terms together get what the fit
term (known before casting) leaves, less ``MASSPROPS_BUDGET_MARGIN``, but at least
``MASSPROPS_QUADRATURE_FLOOR`` of the tolerance.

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
from ``c`` for higher moments).  ``gaps``: the CAD model's own gaps at its edges, which
its edge tolerances allow (a sewn model's faces may miss their shared edges by 1e-2 mm):
the solid is only defined to that, so each face is charged its area x the largest
measured distance of its edges' 3D curves from it (``Face.edge_gap``; ~1e-13 mm on
well-made parts), or of the gaps between its loops' consecutive edges where larger
(``Face.loop_gap``: a vertex off its edges' lines).  ``inconsistent``: rays that grouping could not resolve are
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

import collections
import math
import os
import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit

from .bezier import grid_derivatives, unit_direction

from . import tolerances
from .allhits import _n_threads, build_bvh, check_patches
from .grouping import REASONS as _REASONS, residual_floor
from .kernel import KernelConfig
from .patchset import PatchSet

__all__ = ["DIRECTION", "DIRECTION_CANDIDATES", "EmptySolidError", "InconsistentSolidError",
           "MassProperties", "SolidProperties", "mass_properties", "ray_frame",
           "choose_direction", "edge_on_areas", "integrate_rays", "kernel_config",
           "repair_config", "moments_to_properties", "add_arguments", "run"]

#: The ray direction: (pi/10, e/10, 1) normalized.  Its components are irrational-ish and
#: pairwise different, so it is not along an axis, an axis plane or a 45-degree diagonal.
DIRECTION = np.array([math.pi / 10.0, math.e / 10.0, 1.0]) / math.sqrt(
    (math.pi / 10.0) ** 2 + (math.e / 10.0) ** 2 + 1.0)

#: The first axis of the projection plane is this vector minus its component along
#: DIRECTION (normalized): also generic, so grid lines do not line up with projected edges.
#: For a direction within 10 degrees of it (one given by the caller: DIRECTION_CANDIDATES
#: keep away from it) the second is used.
_AXIS_HINT = np.array([math.sqrt(2.0) - 1.0, 1.0, math.sqrt(3.0) - 1.0])
_AXIS_HINT_2 = np.array([1.0, math.sqrt(5.0) - 2.0, -(math.sqrt(7.0) - 2.0)])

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
    max_chord : float
        The longest segment of any ray of the frame inside the control-point box, which
        holds the solid: so no ray's spans add up to more.  A ray inside the box leaves
        it through the nearer of each axis' two faces, so its segment is at most
        ``min_i extent_i / |d_i|`` long (and at most ``t_hi - t_lo``); a thin plate's is
        its thickness over the ray's cosine, not its box's extent along the rays.
    """

    center: np.ndarray
    axes: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    t_lo: float
    t_hi: float
    t_start: float
    diag: float
    max_chord: float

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
    lo3, hi3 = tolerances.point_bounds(pts)
    c = 0.5 * (lo3 + hi3)
    diag = tolerances.length_scale(pts)
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    hint = _AXIS_HINT
    if abs(hint @ d) > math.cos(math.radians(10.0)) * np.linalg.norm(hint):
        hint = _AXIS_HINT_2
    e1 = hint - (hint @ d) * d
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    axes = np.array([e1, e2, d])
    loc = (pts - c) @ axes.T
    pad = tolerances.MASSPROPS_PLANE_PAD_REL * diag
    llo, lhi = tolerances.point_bounds(loc)
    lo = llo[:2] - pad
    hi = lhi[:2] + pad
    t_lo, t_hi = float(llo[2]), float(lhi[2])
    # Longest chord of the box (see RayFrame.max_chord), rounded up by a few ulps
    ext = hi3 - lo3
    ad = np.abs(d)
    slab = np.min(np.where(ad > 0.0, ext / np.where(ad > 0.0, ad, 1.0), np.inf))
    max_chord = float(min(t_hi - t_lo, slab * (1.0 + 8.0 * np.finfo(float).eps)))
    return RayFrame(c, axes, lo, hi, t_lo, t_hi, t_lo - tolerances.MASSPROPS_START_REL * diag,
                    diag, max_chord)


def _direction_candidates(n=240):
    """(K, 3) float: DIRECTION, then the generic points of a golden-angle spiral of ``n``
    over the upper half sphere (a direction and its opposite cast the same chords): those
    at least 10 degrees off every axis plane, whose components' magnitudes differ by at
    least 0.05 (no 45-degree diagonal plane) and at least 10 degrees off ``_AXIS_HINT``
    (which ray_frame projects on the plane), in spiral order."""
    out = [DIRECTION]
    hint = _AXIS_HINT / np.linalg.norm(_AXIS_HINT)
    off_plane = math.sin(math.radians(10.0))
    golden = math.pi * (3.0 - math.sqrt(5.0))
    for i in range(n):
        z = 1.0 - (i + 0.5) / n
        r = math.sqrt(1.0 - z * z)
        phi = 0.5 + i * golden
        d = np.array([r * math.cos(phi), r * math.sin(phi), z])
        a = np.sort(np.abs(d))
        if a[0] < off_plane or np.min(np.diff(a)) < 0.05:
            continue
        if abs(d @ hint) > math.cos(math.radians(10.0)):
            continue
        out.append(d)
    return np.array(out)


#: The ray directions :func:`choose_direction` picks from, DIRECTION first.
DIRECTION_CANDIDATES = _direction_candidates()


@njit(cache=True, nogil=True)
def _edge_on(unit, dA, has, group, n_groups, dirs, c0):
    """:func:`edge_on_areas`' sums from the unit normals ``unit (P, m, 3)``, their areas
    ``dA (P, m)``, whether each has a normal ``has (P, m)``, the patches' face groups
    ``group (P,)`` of ``n_groups`` and the directions ``dirs (K, 3)``."""
    P, m = dA.shape
    K = dirs.shape[0]
    grazing = np.zeros(K)
    cmax = np.zeros((n_groups, K))
    garea = np.zeros(n_groups)
    for p in range(P):
        g = group[p]
        for s in range(m):
            garea[g] += dA[p, s]
            if not has[p, s]:
                continue    # (a pole's sample has no normal: it neither counts nor excuses)
            for k in range(K):
                c = abs(unit[p, s, 0] * dirs[k, 0] + unit[p, s, 1] * dirs[k, 1]
                        + unit[p, s, 2] * dirs[k, 2])
                if c < c0:
                    grazing[k] += dA[p, s] * (1.0 - c / c0)
                if c > cmax[g, k]:
                    cmax[g, k] = c
    walls = np.zeros(K)
    for g in range(n_groups):
        for k in range(K):
            if cmax[g, k] < c0:
                walls[k] += garea[g] * (1.0 - cmax[g, k] / c0)
    return walls, grazing


def _surface_samples(control_points, face=None, points=3):
    """Unit normals ``(P, m, 3)`` at ``points`` x ``points`` Gauss points per patch (zero
    where the normal vanishes), their areas ``(P, m)``, whether each has a normal, the
    patches' face groups ``(P,)`` and their count, and the total area (see
    :func:`edge_on_areas`)."""
    cp = np.asarray(control_points, float)
    P = cp.shape[0]
    gx, gw = _gauss(points)
    _, Su, Sv = grid_derivatives(cp, gx, gx)
    n = np.cross(Su, Sv).reshape(P, points * points, 3)
    ln = np.sqrt((n * n).sum(axis=-1))
    dA = ln * np.outer(gw, gw).ravel()
    has = ln > 0.0
    unit = n / np.where(has, ln, 1.0)[..., None]
    # Faces: a patch of face -1 is its own
    f = np.full(P, -1, np.int64) if face is None else np.asarray(face, np.int64)
    key = np.where(f >= 0, f, -1 - np.arange(P))
    _, group = np.unique(key, return_inverse=True)
    return (unit, dA, has, group.astype(np.int64).reshape(P), int(group.max()) + 1 if P else 0,
            float(dA.sum()))


def edge_on_areas(control_points, directions, face=None, samples=None
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """How much of a patch set's surface each direction sees edge-on.

    Parameters
    ----------
    control_points : (P, 4, 4, 3) float
    directions : (K, 3) float
        Unit directions.
    face : (P,) int, optional
        Each patch's face (:class:`PatchSet`); -1, or no ``face``, makes a patch a face of
        its own.
    samples : tuple, optional
        :func:`_surface_samples` of these patches, if computed already.

    Returns
    -------
    walls : (K,) float
        Per direction, the sum over faces of ``area * max(0, 1 - c / c0)``, with ``c`` the
        largest ``|n . d|`` over the face's sample normals (unit, 3 x 3 Gauss points a
        patch) and ``c0 = tolerances.MASSPROPS_EDGE_ON_COS``: a face that holds the
        direction (a plane, a cylinder along it) counts whole, one whose normals turn
        through the edge-on ones (a silhouette crosses it) not at all.
    grazing : (K,) float
        The sum over the sample points of ``dA * max(0, 1 - |n . d| / c0)``: the surface
        seen nearly edge-on, walls and the bands about silhouettes alike.
    area : float
        The surface's area by the same rule (trimmed faces count their whole patches).
    """
    unit, dA, has, group, n_groups, area = (_surface_samples(control_points, face)
                                            if samples is None else samples)
    walls, grazing = _edge_on(unit, dA, has, group, n_groups,
                              np.ascontiguousarray(directions, dtype=np.float64),
                              tolerances.MASSPROPS_EDGE_ON_COS)
    return walls, grazing, area


def choose_direction(control_points, face=None) -> np.ndarray:
    """The ray direction for one solid: DIRECTION, unless the solid shows it much of its
    surface edge-on.

    A face that holds the rays' direction is a step in the chord, which the quadrature
    resolves only at first order, and a surface seen at a grazing angle over a large area
    makes every ray there graze it (a box whose four faces hold DIRECTION took 19x the
    rays of another direction at 1e-4; models/loft.step, whose side DIRECTION grazes,
    2.6x at 1e-5).  From :func:`edge_on_areas` of :data:`DIRECTION_CANDIDATES`
    (thresholds in tolerances.py):

    * walls under DIRECTION over ``MASSPROPS_EDGE_ON_WALLS`` of the surface, and a
      candidate with at most ``MASSPROPS_EDGE_ON_GAIN`` of them: the candidate nearest
      DIRECTION whose walls are under that share (or the least of any candidate's) and
      whose grazing is no more than DIRECTION's (near DIRECTION: the rest of the part is
      seen as before; a raw patch set's small patches about a silhouette count as walls,
      alike from every side);
    * else grazing over ``MASSPROPS_EDGE_ON_GRAZING``: the candidate of least grazing if
      that is at most the gain of DIRECTION's and its walls no more;
    * else, or when no candidate qualifies, DIRECTION.

    The first of equals wins, and it depends on the control points only, so a solid always
    gets the same direction.

    Parameters
    ----------
    control_points : (P, 4, 4, 3) float
    face : (P,) int, optional
        Each patch's face (:class:`PatchSet`; -1 or none: a face of its own).

    Returns
    -------
    (3,) float
        A unit direction (a copy).
    """
    cand = DIRECTION_CANDIDATES
    # (DIRECTION alone first, on 2 x 2 points a patch: most solids keep it, and 3 x 3
    # points for the 96 candidates cost ~200x as much; half the thresholds, for the
    # coarser sampling)
    walls, grazing, area = edge_on_areas(control_points, cand[:1],
                                         samples=_surface_samples(control_points, face, 2))
    if not (walls[0] > 0.5 * tolerances.MASSPROPS_EDGE_ON_WALLS * area
            or grazing[0] > 0.5 * tolerances.MASSPROPS_EDGE_ON_GRAZING * area):
        return DIRECTION.copy()
    walls, grazing, area = edge_on_areas(control_points, cand, face)
    gain = tolerances.MASSPROPS_EDGE_ON_GAIN
    if (walls[0] > tolerances.MASSPROPS_EDGE_ON_WALLS * area
            and walls.min() <= gain * walls[0]):
        few = max(tolerances.MASSPROPS_EDGE_ON_WALLS * area, float(walls.min()))
        ok = np.flatnonzero((walls <= few) & (grazing <= grazing[0]))
        if ok.size:
            near = np.abs(cand[ok] @ DIRECTION)
            return cand[ok[int(np.argmax(near))]].copy()
    elif grazing[0] > tolerances.MASSPROPS_EDGE_ON_GRAZING * area:
        ok = np.flatnonzero((grazing <= gain * grazing[0]) & (walls <= walls[0]))
        if ok.size:
            return cand[ok[int(np.argmin(grazing[ok]))]].copy()
    return DIRECTION.copy()


def _check_direction(direction):
    """None, or a finite non-zero (3,) vector, normalized (:func:`unit_direction`)."""
    return None if direction is None else unit_direction(direction)


def kernel_config(tolerance: float, bits: int = 24, max_depth: int | None = None,
                  refine: bool = True) -> KernelConfig:
    """The chip's configuration for a mass-property tolerance.

    With ``refine=True`` Newton on the float64 patch gives each crossing's t, so the chip
    only has to separate crossings and start Newton: ``MASSPROPS_REFINED_DEPTH`` levels,
    and the rays that leaves in doubt are cast again by :func:`repair_config`'s deeper
    chip (measured: ``bench/massprops.py --depths``).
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


def repair_config(config: KernelConfig) -> KernelConfig | None:
    """The deeper chip that re-casts the rays ``config`` leaves in doubt.

    Those are the inconsistent rays and the rays with a touch, a folded or an unpolished
    crossing (:func:`solidray.grouping.spans`' ``repair_config``).  Used when
    :func:`mass_properties` chooses the chip itself (no ``config``) and refines.
    Returns ``MASSPROPS_REPAIR_DEPTH`` (capped at ``2 L``), or None when ``config`` is as
    deep.
    """
    depth = min(tolerances.MASSPROPS_REPAIR_DEPTH, 2 * config.bits)
    if config.max_depth >= depth:
        return None
    return replace(config, max_depth=depth)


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
def _face_sequences(n_rays, ray, face, maxc):
    """(n_rays, maxc) int: each ray's crossed faces in t order, padded with -1.

    Crossings must be sorted by (ray, t); a ray with more than ``maxc`` crossings keeps its
    first ``maxc`` and its count (``ncross``) tells.
    """
    out = np.full((n_rays, maxc), -1, np.int64)
    cnt = np.zeros(n_rays, np.int64)
    for k in range(ray.shape[0]):
        r = ray[k]
        if cnt[r] < maxc:
            out[r, cnt[r]] = face[k]
        cnt[r] += 1
    return out


@njit(cache=True, nogil=True)
def _crossing_errors(cp, patch, u, v, t, t_lo, t_hi, normal, o, d, ray, bits, newton_rel,
                     roundoff, cos_floor):
    """Per crossing: (fixed point, result size, newton) bounds on its t error.

    fixed point: ``2**-(bits+1)`` of the patch box's largest side over ``|n . d|``;
    result size: half the certified bracket ``t_hi - t_lo``; newton: the float64
    residual ``|S(u, v) - o - t d|`` plus its own round-off (``roundoff`` times
    ``M + |o|_inf + |t|``, M the patch's largest |coordinate|) over ``|n . d|`` where it is
    below ``newton_rel`` of the patch size plus that round-off (converged, the test of
    :func:`solidray.grouping._polish`), else the half bracket.  Each is capped by the half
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
        mag = 0.0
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
            mag = max(mag, abs(lo), abs(hi))
            e = x - o[r, c] - t[k] * d[r, c]
            res2 += e * e
        res = math.sqrt(res2)
        cosv = abs(normal[k, 0] * d[r, 0] + normal[k, 1] * d[r, 1] + normal[k, 2] * d[r, 2])
        cosv = max(cosv, cos_floor)
        half = 0.5 * (t_hi[k] - t_lo[k])
        cap = half + res
        out[k, 0] = min(math.ldexp(big, -(bits + 1)) / cosv, cap)
        out[k, 1] = half
        # float64 rounding of the residual itself (tolerances.NEWTON_ROUNDOFF)
        floor = residual_floor(roundoff, mag, o[r, 0], o[r, 1], o[r, 2], t[k])
        if res <= newton_rel * big + floor:
            out[k, 2] = min((res + floor) / cosv, cap)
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


@njit(cache=True, nogil=True)
def _cell_sums(a, b, T, w, r, bound):
    """(n / r, 10) float: per cell of ``r`` consecutive rays, the sum of ``w`` times the
    ten integrands (:func:`_moment_rows`; with ``bound``, :func:`_bound_rows`) at plane
    points ``a, b`` ((n,) float) for ray sums ``T`` ((n, 3) float), in ray order."""
    k = a.shape[0] // r
    out = np.zeros((k, 10))
    for c in range(k):
        for i in range(c * r, (c + 1) * r):
            x = abs(a[i]) if bound else a[i]
            y = abs(b[i]) if bound else b[i]
            t0, t1, t2 = T[i, 0], T[i, 1], T[i, 2]
            wi = w[i]
            out[c, 0] += t0 * wi
            out[c, 1] += (x * t0) * wi
            out[c, 2] += (y * t0) * wi
            out[c, 3] += t1 * wi
            out[c, 4] += (x * x * t0) * wi
            out[c, 5] += (y * y * t0) * wi
            out[c, 6] += t2 * wi
            out[c, 7] += (x * y * t0) * wi
            out[c, 8] += (x * t1) * wi
            out[c, 9] += (y * t1) * wi
    return out


@njit(cache=True, nogil=True)
def _cell_bound_sums(a, b, bounds, bad, dbad, w, r):
    """(n / r, 4, 10) float: per cell of ``r`` consecutive rays, :func:`_cell_sums` (with
    ``bound``) of each ray's three error integrands ``bounds`` (n, 3, 3), then of ``dbad``
    (3,) on the inconsistent rays ``bad`` (n,) bool (0 on the others): one pass, the same
    sums in the same order."""
    k = a.shape[0] // r
    out = np.zeros((k, 4, 10))
    for c in range(k):
        for i in range(c * r, (c + 1) * r):
            x = abs(a[i])
            y = abs(b[i])
            wi = w[i]
            f = 1.0 if bad[i] else 0.0
            for j in range(4):
                if j < 3:
                    t0, t1, t2 = bounds[i, j, 0], bounds[i, j, 1], bounds[i, j, 2]
                else:
                    t0, t1, t2 = dbad[0] * f, dbad[1] * f, dbad[2] * f
                out[c, j, 0] += t0 * wi
                out[c, j, 1] += (x * t0) * wi
                out[c, j, 2] += (y * t0) * wi
                out[c, j, 3] += t1 * wi
                out[c, j, 4] += (x * x * t0) * wi
                out[c, j, 5] += (y * y * t0) * wi
                out[c, j, 6] += t2 * wi
                out[c, j, 7] += (x * y * t0) * wi
                out[c, j, 8] += (x * t1) * wi
                out[c, j, 9] += (y * t1) * wi
    return out


# ---------------------------------------------------------------------------------------
# Singularity-aware cell correction


@njit(cache=True, nogil=True)
def _fit_linear(x, y, v, sel, det_min):
    """Least-squares plane ``v ~ c0 + c1 x + c2 y`` over the rows where ``sel`` is true.

    ``x, y`` are normalized cell coordinates in [-1, 1].  Returns ((3,) coefficients, ok);
    ok is False when fewer than 4 rows are selected or their spread is too thin (the
    determinant of the normalized normal matrix below ``det_min``).
    """
    c = np.zeros(3)
    m = np.zeros((3, 3))
    r = np.zeros(3)
    n = 0
    for i in range(x.shape[0]):
        if not sel[i]:
            continue
        n += 1
        p1, p2 = x[i], y[i]
        m[0, 0] += 1.0
        m[0, 1] += p1
        m[0, 2] += p2
        m[1, 1] += p1 * p1
        m[1, 2] += p1 * p2
        m[2, 2] += p2 * p2
        r[0] += v[i]
        r[1] += p1 * v[i]
        r[2] += p2 * v[i]
    if n < 4:
        return c, False
    m[1, 0] = m[0, 1]
    m[2, 0] = m[0, 2]
    m[2, 1] = m[1, 2]
    det = (m[0, 0] * (m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1])
           - m[0, 1] * (m[1, 0] * m[2, 2] - m[1, 2] * m[2, 0])
           + m[0, 2] * (m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]))
    if det < det_min * n * n * n:
        return c, False
    # Cramer's rule
    for k in range(3):
        mk = m.copy()
        for i in range(3):
            mk[i, k] = r[i]
        dk = (mk[0, 0] * (mk[1, 1] * mk[2, 2] - mk[1, 2] * mk[2, 1])
              - mk[0, 1] * (mk[1, 0] * mk[2, 2] - mk[1, 2] * mk[2, 0])
              + mk[0, 2] * (mk[1, 0] * mk[2, 1] - mk[1, 1] * mk[2, 0]))
        c[k] = dk / det
    return c, True


@njit(cache=True, nogil=True)
def _pinned_cholesky(m, nco, pivot_min, sc):
    """Scale the upper triangle of a normal matrix ``m`` (its first ``nco`` rows and
    columns) to a unit diagonal, the factors into ``sc``, and factor it in place (upper
    Cholesky).  False where a diagonal entry is not positive or a pivot (squared) is below
    ``pivot_min``: the rows do not pin some direction of the fit down."""
    for a in range(nco):
        if m[a, a] <= 0.0:
            return False
        sc[a] = 1.0 / math.sqrt(m[a, a])
    for a in range(nco):
        for b in range(a, nco):
            m[a, b] *= sc[a] * sc[b]
    for a in range(nco):
        d = m[a, a]
        for k in range(a):
            d -= m[k, a] * m[k, a]
        if d < pivot_min:
            return False
        d = math.sqrt(d)
        m[a, a] = d
        for b in range(a + 1, nco):
            e = m[a, b]
            for k in range(a):
                e -= m[k, a] * m[k, b]
            m[a, b] = e / d
    return True


@njit(cache=True, nogil=True)
def _fit_poly(x, y, v, sel, degree, pivot_min):
    """Least-squares polynomial of total degree 2 or 3 (:func:`_poly`'s monomials)
    ``v ~ p(x, y)`` over the rows where ``sel`` is true, in cell coordinates [-1, 1].

    Returns ((10,) coefficients, ok).  ok is False when fewer than twice as many rows as
    coefficients are selected, or when the normal matrix, scaled to a unit diagonal, has
    a Cholesky pivot below ``pivot_min`` (the rows do not pin some direction of the
    polynomial down: a thin strip of rays).
    """
    nco = 6 if degree == 2 else 10
    c = np.zeros(10)
    m = np.zeros((10, 10))
    r = np.zeros(10)
    ph = np.zeros(10)
    n = 0
    for i in range(x.shape[0]):
        if not sel[i]:
            continue
        n += 1
        p1, p2 = x[i], y[i]
        ph[0] = 1.0
        ph[1] = p1
        ph[2] = p2
        ph[3] = p1 * p1
        ph[4] = p1 * p2
        ph[5] = p2 * p2
        ph[6] = p1 * p1 * p1
        ph[7] = p1 * p1 * p2
        ph[8] = p1 * p2 * p2
        ph[9] = p2 * p2 * p2
        for a in range(nco):
            r[a] += ph[a] * v[i]
            for b in range(a, nco):
                m[a, b] += ph[a] * ph[b]
    if n < 2 * nco:
        return c, False
    # Scale to a unit diagonal, then Cholesky (upper, in place)
    sc = np.zeros(10)
    if not _pinned_cholesky(m, nco, pivot_min, sc):
        return c, False
    for a in range(nco):
        r[a] *= sc[a]
    # Solve R^T z = r, then R c = z
    z = np.zeros(10)
    for a in range(nco):
        e = r[a]
        for k in range(a):
            e -= m[k, a] * z[k]
        z[a] = e / m[a, a]
    for a in range(nco - 1, -1, -1):
        e = z[a]
        for k in range(a + 1, nco):
            e -= m[a, k] * c[k]
        c[a] = e / m[a, a]
    for a in range(nco):
        c[a] *= sc[a]
    return c, True


@njit(cache=True, nogil=True)
def _planar_side(faces, nc, k, i, face_planar):
    """Whether every face that ray ``i`` of cell ``k`` crosses is a plane
    (``face_planar`` (F,) bool by face index; None or a face below 0: unknown, False)."""
    if face_planar is None:
        return False
    n = nc[k, i]
    if n > faces.shape[2]:
        return False
    for j in range(n):
        f = faces[k, i, j]
        if f < 0 or f >= face_planar.shape[0] or not face_planar[f]:
            return False
    return True


@njit(cache=True, nogil=True)
def _across_pinned(x, y, sel, g1, g2, pivot_min):
    """Whether the rows where ``sel`` is true pin down
    ``v ~ c0 + c1 x + c2 y + c3 s^2 + c4 t^2``, ``s`` the coordinate along ``(g1, g2)`` (a
    line's normal) and ``t`` along the line: at least 10 rows and every Cholesky pivot of
    the normal matrix, scaled to a unit diagonal, at least ``pivot_min`` (as
    :func:`_fit_poly`).  False for a strip of rays in two straight rows, whatever its
    slant to the line (on two parallel lines some ``s^2 - k t^2`` is linear): a slanted
    strip's spread in ``s`` comes from running along the line, where curvature along it
    would pass for curvature across it."""
    gn = math.sqrt(g1 * g1 + g2 * g2)
    if not gn > 0.0:
        return False
    u1, u2 = g1 / gn, g2 / gn
    nb = 5
    m = np.zeros((nb, nb))
    ph = np.zeros(nb)
    n = 0
    for i in range(x.shape[0]):
        if not sel[i]:
            continue
        n += 1
        sv = u1 * x[i] + u2 * y[i]
        tv = u1 * y[i] - u2 * x[i]
        ph[0] = 1.0
        ph[1] = x[i]
        ph[2] = y[i]
        ph[3] = sv * sv
        ph[4] = tv * tv
        for a in range(nb):
            for b in range(a, nb):
                m[a, b] += ph[a] * ph[b]
    if n < 2 * nb:
        return False
    return _pinned_cholesky(m, nb, pivot_min, np.zeros(nb))


@njit(cache=True, nogil=True)
def _rows_add(out, w, a, b, g0, g1, g2):
    """out (10,) += w * the ten moment integrands of ray sums (g0, g1, g2) at (a, b)."""
    out[0] += w * g0
    out[1] += w * a * g0
    out[2] += w * b * g0
    out[3] += w * g1
    out[4] += w * a * a * g0
    out[5] += w * b * b * g0
    out[6] += w * g2
    out[7] += w * a * b * g0
    out[8] += w * a * g1
    out[9] += w * b * g1


@njit(cache=True, nogil=True, inline="always")
def _poly(cq, x, y):
    """The cubic ``cq (10,)`` at (x, y), monomials in the order 1, x, y, x^2, xy, y^2,
    x^3, x^2 y, x y^2, y^3 (a plane has zeros past the third)."""
    return (cq[0] + x * (cq[1] + x * (cq[3] + x * cq[6]) + y * (cq[4] + x * cq[7]))
            + y * (cq[2] + y * (cq[5] + y * cq[9] + x * cq[8])))


@njit(cache=True, nogil=True)
def _model_value(kind, l, c, nrm, a, b):
    """(phi, g0, g1, g2): the singular model at (a, b): g_k = phi c_k(x, y), phi = [L > 0]
    (kind 1, a kink) or sqrt(L_+) (kind 2, a fold), L = l0 + l1 a + l2 b; ``c (3, 10)``
    cubics (:func:`_poly`) in the cell coordinates x = (a - nrm[0]) / nrm[2],
    y = (b - nrm[1]) / nrm[3]."""
    L = l[0] + l[1] * a + l[2] * b
    if L <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    phi = 1.0 if kind == 1 else math.sqrt(L)
    x = (a - nrm[0]) / nrm[2]
    y = (b - nrm[1]) / nrm[3]
    return phi, phi * _poly(c[0], x, y), phi * _poly(c[1], x, y), phi * _poly(c[2], x, y)


@njit(cache=True, nogil=True)
def _model_point(out, w, x, y, swap, c, nrm):
    """Add one quadrature point of weight w of a cell model's fits ``c`` (3, 10) (cell
    coordinates ``nrm``, as :func:`_model_value`) to ``out`` (:func:`_rows_add`); (x, y)
    are swapped into (a, b) when ``swap``."""
    if swap:
        a, b = y, x
    else:
        a, b = x, y
    u = (a - nrm[0]) / nrm[2]
    v = (b - nrm[1]) / nrm[3]
    _rows_add(out, w, a, b, _poly(c[0], u, v), _poly(c[1], u, v), _poly(c[2], u, v))


@njit(cache=True, nogil=True)
def _model_integral(kind, l, c, nrm, a0, a1, b0, b1, gx, gw, out):
    """out (10,) += the ten moments of the singular model over [a0, a1] x [b0, b1].

    The inner integral runs along the axis with the larger |dL/d.|: a Gauss rule on the
    part where L > 0 (a kink: the integrand is a polynomial there), or, for a fold, in
    ``u = sqrt(L)`` (``sqrt(L) dx = 2 u^2 / L_x du``: a polynomial again).  The outer
    integral is split where the line L = 0 leaves the cell's sides; on each piece a fold's
    inner integral behaves like (y - y_end)^(k/2) at the ends, so each half of a piece is
    integrated in ``y = y_end +- s v^2`` (smooth in v).  ``gx, gw``: Gauss-Legendre nodes
    and weights on [0, 1] (8 points: exact for the kink, ~1e-12 relative for the fold).
    """
    swap = abs(l[2]) > abs(l[1])
    if swap:
        lx, ly = l[2], l[1]
        x0, x1, y0, y1 = b0, b1, a0, a1
    else:
        lx, ly = l[1], l[2]
        x0, x1, y0, y1 = a0, a1, b0, b1
    if lx == 0.0:
        return
    bp = np.empty(4)
    nb = 0
    bp[nb] = y0
    nb += 1
    if ly != 0.0:
        for xe in (x0, x1):
            yb = -(l[0] + lx * xe) / ly
            if y0 < yb < y1:
                bp[nb] = yb
                nb += 1
    bp[nb] = y1
    nb += 1
    bs = np.sort(bp[:nb])
    ng = gx.shape[0]
    for piece in range(nb - 1):
        ya, yb = bs[piece], bs[piece + 1]
        if yb <= ya:
            continue
        ym = 0.5 * (ya + yb)
        nhalf = 2 if kind == 2 else 1
        for half in range(nhalf):
            for jo in range(ng):
                if kind == 2:
                    v = gx[jo]
                    if half == 0:
                        y = ya + (ym - ya) * v * v
                        wy = gw[jo] * 2.0 * (ym - ya) * v
                    else:
                        y = yb - (yb - ym) * v * v
                        wy = gw[jo] * 2.0 * (yb - ym) * v
                else:
                    y = ya + (yb - ya) * gx[jo]
                    wy = gw[jo] * (yb - ya)
                Ly = l[0] + ly * y
                xs_ = -Ly / lx
                if lx > 0.0:
                    xs, xe = max(x0, xs_), x1
                else:
                    xs, xe = x0, min(x1, xs_)
                if xe <= xs:
                    continue
                if kind == 1:
                    for ji in range(ng):
                        x = xs + (xe - xs) * gx[ji]
                        _model_point(out, wy * gw[ji] * (xe - xs), x, y, swap, c, nrm)
                else:
                    us = math.sqrt(max(Ly + lx * xs, 0.0))
                    ue = math.sqrt(max(Ly + lx * xe, 0.0))
                    for ji in range(ng):
                        u = us + (ue - us) * gx[ji]
                        x = (u * u - Ly) / lx
                        _model_point(out, wy * gw[ji] * (ue - us) * 2.0 * u * u / lx, x, y,
                                     swap, c, nrm)


#: :func:`_conic_integral` cuts each interval until every singular point of its integrand
#: (a root, a breakpoint, a complex root pair's nearest point) is at least one segment
#: length away from each segment, except at an end where it is integrated in a variable
#: smooth there: an 8-node Gauss rule then errs below ~1e-12 relative (the singularity
#: lies at 3 in the segment's [-1, 1]: a Bernstein ellipse of 5.8, 5.8^-16).  At most
#: this many segments per interval (a tangency closer than 2^-40 of the cell).
_FOLD_SEGMENTS = 96


@njit(cache=True, nogil=True, inline="always")
def _roots2(A, B, C, pos, rad, n):
    """Append the roots of ``A t^2 + B t + C`` to ``pos, rad`` from index n: real roots
    with radius 0 (the stable formula; A or B may be 0), a complex pair as its real part
    and |imaginary part|; returns the new count."""
    if A == 0.0:
        if B != 0.0:
            pos[n] = -C / B
            rad[n] = 0.0
            n += 1
        return n
    disc = B * B - 4.0 * A * C
    if disc < 0.0:
        pos[n] = -B / (2.0 * A)
        rad[n] = math.sqrt(-disc) / (2.0 * abs(A))
        return n + 1
    sq = math.sqrt(disc)
    q = -0.5 * (B + sq) if B >= 0.0 else -0.5 * (B - sq)
    if q == 0.0:
        pos[n] = 0.0
        rad[n] = 0.0
        return n + 1
    pos[n] = q / A
    rad[n] = 0.0
    pos[n + 1] = C / q
    rad[n + 1] = 0.0
    return n + 2


@njit(cache=True, nogil=True, inline="always")
def _cut_points(pos, rad, n, out):
    """Fill ``out`` with -1, the real roots among ``pos, rad`` (n,) that lie inside
    (-1, 1), in increasing order, and 1; returns how many (:func:`_conic_integral`'s
    pieces of [-1, 1])."""
    out[0] = -1.0
    k = 1
    for i in range(n):
        if rad[i] == 0.0 and -1.0 < pos[i] < 1.0:
            # insertion: at most a handful of roots
            j = k
            while j > 1 and out[j - 1] > pos[i]:
                out[j] = out[j - 1]
                j -= 1
            out[j] = pos[i]
            k += 1
    out[k] = 1.0
    return k + 1


@njit(cache=True, nogil=True)
def _segments(lo, hi, pos, rad, n, seg):
    """Cut [lo, hi] for :func:`_conic_integral`: rows of ``seg`` (k, 3) are (start, end,
    anchor) with anchor -1 (plain), 0 (a singular point at the start) or 1 (at the end);
    returns k.  ``pos, rad`` (n,): the integrand's singular points (real part, distance
    from the real line)."""
    L = hi - lo
    # (a singular point at a segment's end, to round-off: ~90 units of it in the ends'
    # magnitude, as the conic's roots come out of a quadratic formula)
    eps = 1e-14 * max(L, abs(lo), abs(hi))
    stack = np.empty((2 * _FOLD_SEGMENTS + 2, 2))
    stack[0, 0] = lo
    stack[0, 1] = hi
    ns = 1
    k = 0
    while ns > 0 and k < seg.shape[0]:
        ns -= 1
        a, b = stack[ns, 0], stack[ns, 1]
        h = b - a
        at_a = False
        at_b = False
        ok = True
        for i in range(n):
            if rad[i] == 0.0 and abs(pos[i] - a) <= eps:
                at_a = True
                continue
            if rad[i] == 0.0 and abs(pos[i] - b) <= eps:
                at_b = True
                continue
            dx = max(a - pos[i], pos[i] - b, 0.0)
            if dx * dx + rad[i] * rad[i] < h * h:
                ok = False
        if ok and at_a and at_b:
            ok = False
        if ok or ns + 2 > stack.shape[0] or k + ns + 2 > seg.shape[0] or h <= 4.0 * eps:
            seg[k, 0] = a
            seg[k, 1] = b
            seg[k, 2] = 0.0 if at_a else (1.0 if at_b else -1.0)
            k += 1
            continue
        m = 0.5 * (a + b)
        # (the right half first off the stack: segments come out in order)
        stack[ns, 0] = m
        stack[ns, 1] = b
        stack[ns + 1, 0] = a
        stack[ns + 1, 1] = m
        ns += 2
    return k


@njit(cache=True, nogil=True, inline="always")
def _segment_node(a, b, anchor, g, gwt):
    """Node and weight of a Gauss node (``g`` on [0, 1], weight ``gwt``) on [a, b], in
    ``s = a + (b - a) w^2`` (anchor 0) or ``s = b - (b - a) w^2`` (anchor 1), where a
    half-integer power of the distance to that end is smooth, else plain."""
    h = b - a
    if anchor == 0.0:
        return a + h * g * g, gwt * 2.0 * h * g
    if anchor == 1.0:
        return b - h * g * g, gwt * 2.0 * h * g
    return a + h * g, gwt * h


@njit(cache=True, nogil=True)
def _conic_integral(lq, c, nrm, gx, gw, out, root):
    """out (10,) += the ten moments of a model on a conic over its cell: a fold's
    ``g_k = sqrt(Q_+) c_k`` (``root``) or a kink's ``g_k = [Q > 0] c_k``, with Q the
    quadratic ``lq`` (10,) and c (3, 10) cubics, all in the cell coordinates x, y in
    [-1, 1] (``nrm`` = centre and half sides, as :func:`_model_value`).

    Q > 0 is a region bounded by a conic.  The inner integral runs along the axis with the
    larger |dQ/d.| at the centre, over the intervals where Q > 0 between its roots and the
    cell's sides; the outer one is singular where a root crosses a side (Q(+-1, y) = 0) or
    two roots meet (the discriminant in x vanishes).  Each is cut at and graded towards
    its singular points (:func:`_segments`, including complex root pairs near the real
    line: a near tangency) and integrated on each segment with ``gx, gw`` (Gauss-Legendre
    on [0, 1]), in a variable smooth at a singular end (:func:`_segment_node`).
    """
    swap = abs(lq[2]) > abs(lq[1])
    # Q in (inner s, outer t): Q = A s^2 + (b0 + b1 t) s + (c0 + c1 t + c2 t^2)
    if swap:
        A, b0, b1, c0, c1, c2 = lq[5], lq[2], lq[4], lq[0], lq[1], lq[3]
    else:
        A, b0, b1, c0, c1, c2 = lq[3], lq[1], lq[4], lq[0], lq[2], lq[5]
    ha, hb = nrm[2], nrm[3]
    jac = ha * hb
    # Singular points of the outer integrand
    opos = np.empty(8)
    orad = np.empty(8)
    no = 0
    for side in (-1.0, 1.0):
        no = _roots2(c2, c1 + side * b1, A + side * b0 + c0, opos, orad, no)
    no = _roots2(b1 * b1 - 4.0 * A * c2, 2.0 * b0 * b1 - 4.0 * A * c1,
                 b0 * b0 - 4.0 * A * c0, opos, orad, no)
    if A == 0.0 and b1 != 0.0:
        opos[no] = -b0 / b1
        orad[no] = 0.0
        no += 1
    # the real ones inside cut the outer range into pieces
    bs = np.empty(no + 2)
    nb = _cut_points(opos, orad, no, bs)
    ng = gx.shape[0]
    oseg = np.empty((_FOLD_SEGMENTS, 3))
    iseg = np.empty((_FOLD_SEGMENTS, 3))
    ipos = np.empty(2)
    irad = np.empty(2)
    cut = np.empty(4)
    for piece in range(nb - 1):
        if bs[piece + 1] <= bs[piece]:
            continue
        nos = _segments(bs[piece], bs[piece + 1], opos, orad, no, oseg)
        for so in range(nos):
            for jo in range(ng):
                t, wt = _segment_node(oseg[so, 0], oseg[so, 1], oseg[so, 2], gx[jo], gw[jo])
                B = b0 + b1 * t
                C = c0 + c1 * t + c2 * t * t
                ni = _roots2(A, B, C, ipos, irad, 0)
                # the inner intervals: [-1, 1] cut at the real roots inside
                nct = _cut_points(ipos, irad, ni, cut)
                for iv in range(nct - 1):
                    s0, s1 = cut[iv], cut[iv + 1]
                    if s1 <= s0:
                        continue
                    sm = 0.5 * (s0 + s1)
                    if A * sm * sm + B * sm + C <= 0.0:
                        continue
                    nis = _segments(s0, s1, ipos, irad, ni, iseg)
                    for si in range(nis):
                        for ji in range(ng):
                            s, ws = _segment_node(iseg[si, 0], iseg[si, 1], iseg[si, 2],
                                                  gx[ji], gw[ji])
                            Q = A * s * s + B * s + C
                            if Q <= 0.0:
                                continue
                            x, y = (t, s) if swap else (s, t)
                            phi = math.sqrt(Q) if root else 1.0
                            _rows_add(out, wt * ws * jac * phi, nrm[0] + ha * x,
                                      nrm[1] + hb * y, _poly(c[0], x, y), _poly(c[1], x, y),
                                      _poly(c[2], x, y))


@njit(cache=True, nogil=True)
def _conic_value(lq, c, nrm, a, b, root):
    """(phi, g0, g1, g2) of a model on a conic (:func:`_conic_integral`) at (a, b)."""
    x = (a - nrm[0]) / nrm[2]
    y = (b - nrm[1]) / nrm[3]
    Q = _poly(lq, x, y)
    if Q <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    phi = math.sqrt(Q) if root else 1.0
    return phi, phi * _poly(c[0], x, y), phi * _poly(c[1], x, y), phi * _poly(c[2], x, y)


@njit(cache=True, nogil=True, inline="always")
def _graph_conic(lq):
    """Whether the quadratic ``lq`` (cell coordinates) rises strictly along its linear
    part's gradient g everywhere in the cell, so that Q = 0 there is one curve, a graph
    over the direction across g: the sum M of its quadratic coefficients' magnitudes at
    most |g| / 4 (its gradient's quadratic part is at most 2 sqrt(2) M in the cell).  A
    fitted conic with a second branch or a closed loop in the cell could hold a region
    where the model is on that no ray samples, an error no rule would see."""
    g = math.sqrt(lq[1] * lq[1] + lq[2] * lq[2])
    return abs(lq[3]) + abs(lq[4]) + abs(lq[5]) <= 0.25 * g


@njit(cache=True, nogil=True, inline="always")
def _two_groups(sig, k):
    """``(s0, s1, two)``: the signatures of cell k's rays ``sig[k]`` and whether there are
    exactly two of them and no inconsistent ray (-1)."""
    s0 = sig[k, 0]
    s1 = s0
    two = s0 != -1
    for i in range(sig.shape[1]):
        if sig[k, i] == -1:
            two = False
        elif sig[k, i] != s0:
            if s1 == s0:
                s1 = sig[k, i]
            elif sig[k, i] != s1:
                two = False
    return s0, s1, two and s1 != s0


@njit(cache=True, nogil=True)
def _step_cells(sig, t0):
    """(m,) bool: cells whose rays (signatures ``sig`` (m, r), chords ``t0`` (m, r)) fall
    in exactly two structure groups whose chords do not meet: every chord of one differs
    from every chord of the other by more than either group's own spread, as across a
    wall along the rays (a step), not a kink or a fold, where they meet at the line."""
    m, r = sig.shape
    out = np.zeros(m, np.bool_)
    for k in range(m):
        s0, s1, two = _two_groups(sig, k)
        if not two:
            continue
        lo0 = lo1 = np.inf
        hi0 = hi1 = -np.inf
        for i in range(r):
            x = t0[k, i]
            if sig[k, i] == s0:
                lo0 = min(lo0, x)
                hi0 = max(hi0, x)
            else:
                lo1 = min(lo1, x)
                hi1 = max(hi1, x)
        gap = max(lo1 - hi0, lo0 - hi1)
        out[k] = gap > max(hi0 - lo0, hi1 - lo1)
    return out


@njit(cache=True, nogil=True)
def _fit_planes(x, y, T, k, sel, det_min):
    """Plane fits (:func:`_fit_linear`) of cell k's three ray sums ``T[k, :, q]`` over the
    rays ``sel``: coefficients (3, 3) and whether all three are well posed."""
    c = np.zeros((3, 3))
    ok = True
    for q in range(3):
        cq, okq = _fit_linear(x, y, T[k, :, q], sel, det_min)
        c[q] = cq
        ok = ok and okq
    return c, ok


@njit(cache=True, nogil=True)
def _singular_corrections(ra, rb, T, sig, nc, faces, w, rect, n_parent, gx, gw, det_min,
                          pivot_min, kink_conic=True, unseen=None, face_planar=None):
    """Per cell, the corrections of its own rule and of its children's for a kink or a fold.

    A cell whose rays fall in exactly two structure groups A and B (signatures) is modelled
    as a smooth part plus one singular part ``g``.  If A's faces are B's with two
    consecutive crossings of *one* face inserted, the cell holds a fold (silhouette) where
    that pair merges: with B's model extended into A (a quadratic where B's rays pin it
    down, else a plane), the pair's signed length
    ``l`` has ``l^2`` smooth, modelled by L, and ``g_k = sqrt(L_+) c_k(a, b)`` with
    ``c_k`` models of the pair's part of T_k over |l|.  Otherwise, if A and B cross
    equally many faces (one face replaced by another: a projected edge) or A's are B's
    with a pair of *different* faces inserted (a span that shrinks to an edge), the chord
    is continuous with a kink: the models of A's and B's ray sums (least squares) meet
    where L = T0_B - T0_A = 0, ``g = (T_B - T_A)(a, b) [L > 0]``.  The models are
    quadratics (L, the fold's c_k, the kink's T0 and T1; the kink's T2 a cubic) where the
    group's rays pin them down (:func:`_fit_poly`), else planes (a kink side whose faces
    are all planes has T0 exactly a plane, and the other side's quadratic still makes L
    one): L = 0 is then a conic
    (:func:`_conic_integral`), else a line (:func:`_model_integral`).  The correction of a
    rule R is ``int g - R(g)``, so R(f) + correction = int g + R(f - g): the rule only
    integrates the (smoother) rest.  The models are accepted only if L separates the
    groups exactly (every A ray on one side, every B ray on the other) and every plane fit
    is well posed; otherwise the correction is 0 and the cell is left to subdivision.

    Parameters
    ----------
    ra, rb : (m, r) float
        Plane coordinates of the cell's rays: its own rule's ``n_parent`` first, then its
        children's.
    T : (m, r, 3) float
        Ray sums.
    sig, nc : (m, r) int
        Structure signatures (-1: inconsistent) and crossing counts.
    faces : (m, r, c) int
        Faces crossed in t order, -1 padded (rays with more than c crossings: no model).
    w : (m, r) float
        Rule weights (the cell's own rule on the first ``n_parent``, the children's rules
        on the rest).
    rect : (m, 4) float
        ``a0, a1, b0, b1`` of the cell.
    gx, gw : (q,) float
        Gauss-Legendre nodes and weights on [0, 1] for integrating the model.
    det_min : float
        Fits with a thinner spread of rays are refused (see :func:`_fit_linear`).
    pivot_min : float
        Quadratic and cubic fits with a thinner spread of rays fall back to a lower degree
        (see :func:`_fit_poly`).
    kink_conic : bool
        Let a kink's T0 fits be quadratics (its L = 0 a conic); False keeps them planes
        (for side-by-side measurements).
    unseen : (m,) bool, optional
        Cells that a face none of their rays crosses may reach (:func:`_unseen_faces`);
        a fold on a conic is charged its difference from the line model only there.
        None: every cell (no footprints known).
    face_planar : (F,) bool, optional
        Which faces are planes (by the indices in ``faces``): a kink side whose rays
        cannot pin T0's curvature is still modelled where every face it crosses is one
        (:func:`_planar_side`).  None: no face is known to be.

    Returns
    -------
    corr_own, corr_kids : (m, 10) float
    unc : (m, 10) float
        The model's own uncertainty: how much its integral changes when L moves by the
        fits' largest residual near L = 0 (the band no ray samples), and for a model on a
        conic at least how far its value lies from the line model's.
    kind : (m,) int
        0 none, 1 kink, 2 fold.
    """
    m, r = ra.shape
    corr_own = np.zeros((m, 10))
    corr_kids = np.zeros((m, 10))
    unc = np.zeros((m, 10))
    kind = np.zeros(m, np.int64)
    for k in range(m):
        s0, s1, two = _two_groups(sig, k)
        if not two:
            continue
        # groups: A the one with more crossings (or the first)
        ia = -1
        ib = -1
        for i in range(r):
            if sig[k, i] == s0 and ia < 0:
                ia = i
            if sig[k, i] == s1 and ib < 0:
                ib = i
        dn = nc[k, ia] - nc[k, ib]
        sa, sb = s0, s1
        if dn < 0:
            sa, sb = s1, s0
            dn = -dn
        if dn != 0 and dn != 2:
            continue
        if dn == 0:
            ksel = 1
        else:
            # A's faces must be B's with one consecutive pair inserted
            if sa == s0:
                fa, fb = faces[k, ia], faces[k, ib]
                na = nc[k, ia]
            else:
                fa, fb = faces[k, ib], faces[k, ia]
                na = nc[k, ib]
            if na > fa.shape[0]:
                continue
            p = 0
            while p < na - 2 and fa[p] == fb[p]:
                p += 1
            match = True
            for j in range(p + 2, na):
                if fa[j] != fb[j - 2]:
                    match = False
            if not match:
                continue
            ksel = 2 if fa[p] == fa[p + 1] else 1
        a0, a1, b0, b1 = rect[k, 0], rect[k, 1], rect[k, 2], rect[k, 3]
        ac, bc = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
        ha, hb = 0.5 * (a1 - a0), 0.5 * (b1 - b0)
        x = (ra[k] - ac) / ha
        y = (rb[k] - bc) / hb
        inA = sig[k] == sa
        inB = sig[k] == sb
        cB, ok = _fit_planes(x, y, T, k, inB, det_min)
        if not ok:
            continue
        resid = np.zeros(r)
        ln = np.zeros(3)    # L in normalized coordinates
        cn = np.zeros((3, 10))
        quad = False        # a model on the conic lq = 0 (else on the line ln = 0)
        lq = np.zeros(10)
        if ksel == 1:
            cA, ok = _fit_planes(x, y, T, k, inA, det_min)
            if not ok:
                continue
            for q in range(3):
                cn[q, :3] = cB[q] - cA[q]
            ln[:] = cn[0, :3]
            # T1 and T2 are quadratic and cubic in (a, b) across plane faces (T0 linear):
            # each side's plane fit leaves a kink of its curvature at the line, which the
            # rules then see.  Fit them to that degree where each group's rays pin it down
            # (else one degree less, else the plane); the line stays T0's
            for q in (1, 2):
                for grp in range(2):
                    inG = inA if grp == 0 else inB
                    for deg in range(q + 1, 1, -1):
                        pg, okg = _fit_poly(x, y, T[k, :, q], inG, deg, pivot_min)
                        if okg:
                            if grp == 0:
                                cn[q, :3] += cA[q]
                                cn[q] -= pg
                            else:
                                cn[q, :3] -= cB[q]
                                cn[q] += pg
                            break
            # Across curved faces T0 is not a plane either, and their edge projects to a
            # curve: where both groups' rays pin them down, T0's fits are quadratics and
            # the kink lies where they meet, on a conic
            okA = okB = False
            pA = np.zeros(10)
            pB = np.zeros(10)
            if kink_conic:
                pA, okA = _fit_poly(x, y, T[k, :, 0], inA, 2, pivot_min)
                pB, okB = _fit_poly(x, y, T[k, :, 0], inB, 2, pivot_min)
            if kink_conic and not (okA and okB):
                # A side whose rays cannot pin T0's curvature: its plane is extrapolated
                # to the line unchecked (the flat half ellipsoid's rim, its base grazed:
                # the entered side two rows of rays wide, T0 curved 300/unit across a
                # cell, a row of kink cells each 4e-9 of the volume off on estimates of
                # 1e-11).  Kept only where its rays stand in three rows or more (its
                # curvature across the line pinned, _across_pinned), so that the rules
                # see it
                # (or where every face its rays cross is a plane: T0 is then linear)
                flatA = not okA and _planar_side(faces, nc, k, ia if sa == s0 else ib,
                                                 face_planar)
                flatB = not okB and _planar_side(faces, nc, k, ib if sa == s0 else ia,
                                                 face_planar)
                g1, g2 = cB[0, 1] - cA[0, 1], cB[0, 2] - cA[0, 2]
                if not ((okA or flatA or _across_pinned(x, y, inA, g1, g2, pivot_min))
                        and (okB or flatB or _across_pinned(x, y, inB, g1, g2, pivot_min))):
                    continue
                # A side that crosses planes only has T0 exactly linear: its plane is
                # exact, and the other side's quadratic still bends the line (a plate's
                # face beside a hole's wall, its rays too few for a quadratic of their own)
                if flatA and okB:
                    pA[:] = 0.0
                    pA[:3] = cA[0]
                    okA = True
                elif flatB and okA:
                    pB[:] = 0.0
                    pB[:3] = cB[0]
                    okB = True
            if okA and okB and _graph_conic(pB - pA):
                quad = True
                cn[0] = pB - pA
                lq[:] = cn[0]
            else:
                pA[:] = 0.0
                pB[:] = 0.0
                pA[:3] = cA[0]
                pB[:3] = cB[0]
            # residuals of the fits that place the line
            for i in range(r):
                if inA[i]:
                    resid[i] = abs(T[k, i, 0] - _poly(pA, x[i], y[i]))
                else:
                    resid[i] = abs(T[k, i, 0] - _poly(pB, x[i], y[i]))
        else:
            # B's ray sums, extended into A: quadratics where B's rays pin them down
            # (B's chord is curved near a second silhouette or across a curved face: a
            # plane's misfit there was charged as the fold line's uncertainty), else planes
            pBq = np.zeros((3, 10))
            for q in range(3):
                pg, okg = _fit_poly(x, y, T[k, :, q], inB, 2, pivot_min)
                if okg:
                    pBq[q] = pg
                else:
                    pBq[q, :3] = cB[q]
            d = np.zeros((r, 3))
            for i in range(r):
                for q in range(3):
                    d[i, q] = T[k, i, q] - _poly(pBq[q], x[i], y[i])
            sg = 0.0
            for i in range(r):
                if inA[i]:
                    sg += d[i, 0]
            sg = 1.0 if sg > 0 else -1.0
            l2 = np.zeros(r)
            c1 = np.zeros(r)
            c2 = np.zeros(r)
            for i in range(r):
                if inA[i]:
                    if sg * d[i, 0] <= 0.0:
                        ok = False
                    l2[i] = d[i, 0] * d[i, 0]
                    c1[i] = d[i, 1] / abs(d[i, 0]) if d[i, 0] != 0.0 else 0.0
                    c2[i] = d[i, 2] / abs(d[i, 0]) if d[i, 0] != 0.0 else 0.0
            if not ok:
                continue
            ln, ok0 = _fit_linear(x, y, l2, inA, det_min)
            cn1, ok1 = _fit_linear(x, y, c1, inA, det_min)
            cn2, ok2 = _fit_linear(x, y, c2, inA, det_min)
            if not (ok0 and ok1 and ok2):
                continue
            cn[0, 0] = sg
            cn[1, :3] = cn1
            cn[2, :3] = cn2
            # Across a curved face the pair's squared length is not a plane (a sphere's
            # is quadratic: 4 (R^2 - rho^2)), nor are the pair's means of t and t^2: fit
            # them as quadratics where A's rays pin one down.  The fold is then where a
            # conic, not a line, meets the cell (_conic_integral)
            lq[:3] = ln
            pq, quad = _fit_poly(x, y, l2, inA, 2, pivot_min)
            quad = quad and _graph_conic(pq)
            if quad:
                lq[:] = pq
            for q in (1, 2):
                pg, okg = _fit_poly(x, y, c1 if q == 1 else c2, inA, 2, pivot_min)
                if okg:
                    cn[q] = pg
            # residuals of the model of l^2 (plus B's fit's residual carried into l:
            # |2 l| d)
            rbb = 0.0
            for i in range(r):
                if inB[i]:
                    rbb = max(rbb, abs(d[i, 0]))
            for i in range(r):
                if inA[i]:
                    resid[i] = (abs(l2[i] - _poly(lq, x[i], y[i]))
                                + 2.0 * abs(d[i, 0]) * rbb)
        # L must separate the groups: > 0 on the singular side (B for a kink, A for a fold)
        pos = inB if ksel == 1 else inA
        if ksel == 1 and not quad:
            lq[:3] = ln
        sgn = 0.0
        for i in range(r):
            if pos[i]:
                sgn += _poly(lq, x[i], y[i])
        if ksel == 1 and sgn < 0:
            for q in range(10):
                lq[q] = -lq[q]
            for q in range(3):
                ln[q] = -ln[q]
        for i in range(r):
            Li = _poly(lq, x[i], y[i])
            if (pos[i] and Li <= 0.0) or (not pos[i] and Li > 0.0):
                ok = False
        if not ok:
            continue
        # The line's position is set by the fits near it: its uncertainty is the largest
        # residual among the third of the rays nearest it (for a kink, A's and B's fits
        # each)
        absL = np.empty(r)
        for i in range(r):
            absL[i] = abs(_poly(lq, x[i], y[i]))
        near = np.sort(absL)[max(r // 3, 1) - 1]
        rA = 0.0
        rB = 0.0
        for i in range(r):
            if absL[i] <= near:
                if inA[i]:
                    rA = max(rA, resid[i])
                else:
                    rB = max(rB, resid[i])
        rho = rA + rB
        # to absolute plane coordinates: x = (a - ac) / ha
        l = np.empty(3)
        l[1] = ln[1] / ha
        l[2] = ln[2] / hb
        l[0] = ln[0] - l[1] * ac - l[2] * bc
        nrm = np.array([ac, bc, ha, hb])
        c = cn
        exact = np.zeros(10)
        if quad:
            _conic_integral(lq, c, nrm, gx, gw, exact, ksel == 2)
        else:
            _model_integral(ksel, l, c, nrm, a0, a1, b0, b1, gx, gw, exact)
        # where L = 0 lies is known to the fit's residual: no ray sits in that band, so
        # no rule sees it; its effect is charged as the model's change when shifted
        for sh in (-1.0, 1.0):
            alt = np.zeros(10)
            if quad:
                lqs = lq.copy()
                lqs[0] += sh * rho
                _conic_integral(lqs, c, nrm, gx, gw, alt, ksel == 2)
            else:
                ls = l.copy()
                ls[0] += sh * rho
                _model_integral(ksel, ls, c, nrm, a0, a1, b0, b1, gx, gw, alt)
            for q in range(10):
                unc[k, q] = max(unc[k, q], abs(alt[q] - exact[q]))
        own = exact.copy()
        kids = exact.copy()
        for i in range(r):
            if quad:
                phi, g0, g1, g2 = _conic_value(lq, c, nrm, ra[k, i], rb[k, i], ksel == 2)
            else:
                phi, g0, g1, g2 = _model_value(ksel, l, c, nrm, ra[k, i], rb[k, i])
            if phi == 0.0:
                continue
            if i < n_parent:
                _rows_add(own, -w[k, i], ra[k, i], rb[k, i], g0, g1, g2)
            else:
                _rows_add(kids, -w[k, i], ra[k, i], rb[k, i], g0, g1, g2)
        # Is a face none of the cell's rays crosses within reach?
        near = True
        if unseen is not None:
            near = unseen[k]
        if quad and (ksel == 1 or near):
            # A kink's conic bends between the rays where nothing checks it (session 15:
            # a thin ellipse's end, a hemisphere whose base the rays graze, where coarse
            # cells' conics left 8e-7 of a second moment on estimates of 5e-11); and a
            # conic model that fits every ray to rounding leaves the rules nothing to
            # disagree on, while a face none of them crosses may end the fold inside the
            # cell (a reviewer's half ellipsoid, whose fold is exactly a conic, converged
            # with a structure no ray saw, entering the ellipsoid and leaving through the
            # cut: 1.0e-6 of the volume on an estimate of 8.5e-8).  The value it gives is
            # then uncertain by at least its difference from the line model's (a kink's
            # T0 and a fold's l^2 as planes).  A fold with no such face near (its rays
            # cross every face whose footprint reaches the cell) has no other surface
            # to end it there
            cl = cn.copy()
            if ksel == 1:
                cl[0, :] = 0.0
                cl[0, :3] = cB[0] - cA[0]
            line = np.zeros(10)
            _model_integral(ksel, l, cl, nrm, a0, a1, b0, b1, gx, gw, line)
            for i in range(n_parent, r):
                phi, g0, g1, g2 = _model_value(ksel, l, cl, nrm, ra[k, i], rb[k, i])
                if phi != 0.0:
                    _rows_add(line, -w[k, i], ra[k, i], rb[k, i], g0, g1, g2)
            for q in range(10):
                unc[k, q] = max(unc[k, q], abs(kids[q] - line[q]))
        corr_own[k] = own
        corr_kids[k] = kids
        kind[k] = ksel
    return corr_own, corr_kids, unc, kind


# ---------------------------------------------------------------------------------------
# Casting one batch of rays


#: Rays below which a cast is not cut up for the threads (each block's set-up, a BVH
#: walk and a few compiled calls, is then a sizeable part of its work).
_SPLIT_MIN = 1024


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
    ncross: np.ndarray = None   # (n,) int: crossings per ray
    faces: np.ndarray = None    # (n, MASSPROPS_MODEL_MAX_CROSSINGS) int: faces crossed, in order
    deepened: int = 0           # consistent rays re-cast by repair_config (Spans.deepened)
    reasons: np.ndarray = None  # (len(grouping.REASONS),) int: the inconsistent rays' reasons


def _reason_counts(s) -> np.ndarray:
    """Inconsistent rays of a :class:`solidray.grouping.Spans` per reason, (len(REASONS),)
    int, each ray counted once (by its first reason)."""
    code = np.array([_REASONS.index(r) for r in s.reason], np.int64)
    _, first = np.unique(np.asarray(s.inconsistent), return_index=True)
    return np.bincount(code[first], minlength=len(_REASONS)).astype(np.int64)


class InconsistentSolidError(ValueError):
    """The rays cross a solid's surface inconsistently too often for it to bound a solid.

    Raised by :func:`integrate_rays` (and so :func:`mass_properties`) when more of the
    rays stay inconsistent, after every re-cast, than
    ``tolerances.MASSPROPS_INCONSISTENT_MIN`` and they stand for more of the projection
    plane than ``MASSPROPS_INCONSISTENT_AREA``: an open shell, inverted faces, a surface
    that crosses itself, or faces misread on import, where the volume is not defined.
    (Rays that slip through gaps at edges are confined to thin bands, charged in the
    estimate and only warned about.)  Attributes ``inconsistent``, ``rays`` and
    ``reasons`` (dict reason -> rays).
    """

    def __init__(self, message, inconsistent=0, rays=0, reasons=None):
        super().__init__(message)
        self.inconsistent = inconsistent
        self.rays = rays
        self.reasons = dict(reasons or {})


class _FitTooCoarse(Exception):
    """Raised by :func:`integrate_rays` (with ``refit``) after its base cells when the fit
    term alone takes more than the share of the tolerance it was given: the caller fits
    the solid again, more closely, before casting more.  ``ratio``: the fit term over the
    tolerance (the largest over volume, centre and inertia)."""

    def __init__(self, ratio, rays):
        super().__init__(f"fit term {ratio:.3g}x the tolerance")
        self.ratio = float(ratio)
        self.rays = int(rays)   # cast before it was found (counted in the result)


class EmptySolidError(ValueError):
    """The first pass of rays finds no volume inside a solid's box.

    Raised by :func:`integrate_rays` (and so :func:`mass_properties`) when the coarse
    pass's volume is at most ``tolerances.MASSPROPS_MIN_VOLUME_REL`` of the box: a shell
    of coincident faces, a sheet, or a solid so thin along every ray that none of the
    first pass's rays (~650) sees its inside.  Its relative tolerance would be relative to
    nothing, and refining chased the floor to the ray budget.
    """


def _check_consistent(counts):
    """Raise :class:`InconsistentSolidError` when the inconsistent rays so far are more
    than ``tolerances.MASSPROPS_INCONSISTENT_MIN`` and stand for more than
    ``MASSPROPS_INCONSISTENT_AREA`` of the projection plane (their rule weights, summed
    over every cell evaluated)."""
    bad, rays = counts["inconsistent"], counts["rays"]
    if (bad <= tolerances.MASSPROPS_INCONSISTENT_MIN or counts["bad_area"]
            <= tolerances.MASSPROPS_INCONSISTENT_AREA * counts["plane_area"]):
        return
    reasons = {r: int(c) for r, c in zip(_REASONS, counts["reasons"]) if c}
    why = ", ".join(f"{r}: {c}" for r, c in reasons.items())
    share = counts["bad_area"] / counts["plane_area"]
    raise InconsistentSolidError(
        f"{bad} of {rays} rays cross its surface inconsistently even after re-casting "
        f"({why}; standing for {share:.2g} of its projection): its patches do not bound a "
        f"closed, "
        f"outward-oriented solid (an open shell, inverted faces, a surface that crosses "
        f"itself, or faces misread on import), so its mass properties are not defined",
        bad, rays, reasons)


def _make_caster(solid: _Solid1, config: KernelConfig, refine: bool, threads,
                 repair_config: KernelConfig | None = None):
    from .grouping import spans

    fr = solid.frame
    d = fr.axes[2]
    face_of = solid.patches.face
    cp = solid.patches.control_points
    newton_rel = tolerances.NEWTON_RESIDUAL_REL
    cos_floor = tolerances.MASSPROPS_COS_FLOOR

    block = tolerances.MASSPROPS_CAST_BLOCK
    nt = _n_threads(threads)

    def cast(a, b) -> _Cast:
        n = a.shape[0]
        if n > block or (nt > 1 and n >= 2 * _SPLIT_MIN):
            # Fixed blocks bound the memory of the chip's results (grazing rays near a
            # silhouette return many) and run on the threads whole, chip, grouping and
            # Newton together; a smaller cast is cut into one block per thread.  Every
            # ray's result is its own, so neither the blocks nor the thread count change
            # a bit
            # (as many blocks of at most `block` rays as that takes, rounded up to a
            # multiple of the threads, all of about one size: a last short block left
            # one thread idle while the other cast a whole one)
            # (never below _SPLIT_MIN rays a block: more threads than that allows would
            # each get a few rays and spend their time on the blocks' set-up)
            nblk = -(-n // block)
            nblk = min(-(-nblk // nt) * nt, max(nblk, n // _SPLIT_MIN))
            size = -(-n // nblk)
            bounds = [(s, min(s + size, n)) for s in range(0, n, size)]
            # Each block writes its rows into the whole cast's arrays, on its thread
            # (concatenating the blocks' arrays afterwards was serial work)
            out = _Cast(np.empty((n, 3)), np.empty(n, np.int64), np.empty(n, bool),
                        np.empty((n, 3, 3)), 0, 0, 0, np.empty(n, np.int64),
                        np.empty((n, tolerances.MASSPROPS_MODEL_MAX_CROSSINGS), np.int64))

            def one(se):
                p = cast1(a[se[0]:se[1]], b[se[0]:se[1]], 1)
                rows = slice(se[0], se[1])
                for f in ("T", "sig", "bad", "bounds", "ncross", "faces"):
                    getattr(out, f)[rows] = getattr(p, f)
                return p.inconsistent, p.repaired, p.crossings, p.deepened, p.reasons

            if nt > 1:
                with ThreadPoolExecutor(min(nt, len(bounds))) as pool:
                    counts = list(pool.map(one, bounds))
            else:
                counts = [one(se) for se in bounds]
            out.inconsistent, out.repaired, out.crossings, out.deepened = (
                int(sum(c[k] for c in counts)) for k in range(4))
            out.reasons = np.sum([c[4] for c in counts], axis=0)
            return out
        return cast1(a, b, nt)

    def cast1(a, b, threads) -> _Cast:
        o = fr.origins(a, b)
        n = o.shape[0]
        dd = np.broadcast_to(d, o.shape)
        s = spans(solid.source, o, dd, config, bvh=solid.bvh, threads=threads, refine=refine,
                  origins_outside=True, repair=True, repair_config=repair_config)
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
                               newton_rel, tolerances.NEWTON_ROUNDOFF, cos_floor)
        bounds = _ray_bounds(n, cr.ray, cr.t, err, shift)
        return _Cast(T, sig, bad, bounds, int(np.unique(s.inconsistent).size), s.repaired,
                     len(cr), np.bincount(cr.ray, minlength=n).astype(np.int64),
                     _face_sequences(n, cr.ray, face_of[cr.patch],
                                     tolerances.MASSPROPS_MODEL_MAX_CROSSINGS), s.deepened,
                     _reason_counts(s))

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
    max_level : int
    leaves : tuple
        ``(level, ci, cj, nx, ny)`` of the leaves ((k,) int each, then the base grid).
    leaf_values, leaf_errors, leaf_signed : (k, 10) float
        Per leaf: value, estimate, and (corrected) cell-rule minus children's-sum (a lazy
        leaf: its corners-and-centre rule minus its own rule, the value).
    leaf_uniform : (k,) bool
        Every ray of the leaf (and its children, corners) crosses the same structure.
    modelled : tuple of int
        (cells tested that were not uniform, kink models, fold models, hidden leaves).
    parts : dict of str -> (10,) float
        The quadrature estimate's parts over the leaves: 'difference' (factor x
        |cell - children|, a lazy leaf's factor x |its two rules' difference|), 'model'
        (kink/fold models' uncertainty), 'charge' (hidden structure).
    leaf_model : (k,) int
        Per leaf: 0 no singular model, 1 a kink model, 2 a fold model.
    leaf_hidden : (k,) bool
        Per leaf: charged for structure its value rays do not see.
    leaf_lazy : (k,) bool
        Per leaf: valued by its own rule, its children not cast
        (``tolerances.MASSPROPS_LAZY_LEVELS``).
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
    leaf_signed: np.ndarray = None
    leaf_uniform: np.ndarray = None
    modelled: tuple = (0, 0, 0, 0)
    parts: dict = None
    leaf_model: np.ndarray = None
    leaf_hidden: np.ndarray = None
    leaf_lazy: np.ndarray = None


def _gauss(n):
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1.0), 0.5 * w


def _hidden_share(gx):
    """Largest shares of a leaf that a region free of its value rays, but holding a probe
    ray, can cover: (probe at a child's corner, probe anywhere on the leaf's boundary, probe
    on the boundary of a lazy leaf).

    The value rays of a leaf are its four children's Gauss points ``gx`` (in [0, 1] of a
    child), so along each axis of the leaf they lie in rows at ``(k + gx) / 2``, k = 0, 1.
    A convex region that holds none of them, but holds the probe that saw it, lies between
    two neighbouring rows (or between a row and the leaf's edge) that the probe lies
    between: at most that gap times the leaf's length.  The children's corners lie on the
    lines 0, 1/2 and 1, inside the edge strips and the gap between the two children, so
    the first share is the wider of those (3 points: ``(1 - 0.8873 + 0.1127) / 2 = 0.113``
    of the leaf); a finer neighbour's ray can sit on the boundary beside any gap, so the
    second is the widest gap, which lies within a child (``(0.5 - 0.1127) / 2 = 0.194``).
    A lazy leaf (valued by its own rule, its children not cast) has its own Gauss points
    for value rays: the third share is their widest gap (``0.5 - 0.1127 = 0.387``).
    (A non-convex hidden structure, such as a thin curved slot between the rays, can
    exceed them.)

    The strip argument is not a proof: a convex region need not lie between two rows of
    one axis.  A thin triangle from a leaf corner to the opposite corner, threading between
    the value points, covers 0.096 of the leaf, above the 0.056 edge strip that corner lies
    in (``tests/test_massprops.py`` checks that every child-corner share is at least the
    largest value-free triangle with its apex at the probe).  A random search over convex
    polygons found at most 0.101 of the leaf for a child-corner probe, under
    the 0.113 used.
    """
    g = np.asarray(gx, float)
    rows = np.sort(np.concatenate([g / 2.0, (1.0 + g) / 2.0]))
    gaps = np.diff(np.concatenate([[0.0], rows, [1.0]]))
    edge = g.min() / 2.0
    between = (1.0 - g.max() + g.min()) / 2.0
    own = np.diff(np.concatenate([[0.0], np.sort(g), [1.0]]))
    return float(max(edge, between)), float(gaps.max()), float(own.max())


#: Most cells a store reserves up front (about 0.2 GB of address space over all stores).
_ROWS_CAP = 300_000


class _Rows:
    """Rows appended block by block, read as one array: a buffer that doubles when full,
    so that reading after every append costs no copy of what came before (a list joined
    by np.concatenate each round would).  ``rows`` is a view, valid until the next
    append.  ``capacity``: rows to reserve at the first append (np.empty reserves
    address space; pages are only touched when written)."""

    def __init__(self, capacity=16):
        self._buf = None
        self._n = 0
        self._cap = int(capacity)

    def __len__(self):
        return self._n

    def append(self, block):
        block = np.asarray(block)
        k = block.shape[0]
        if self._buf is None:
            self._buf = np.empty((max(2 * k, self._cap),) + block.shape[1:], block.dtype)
        elif self._n + k > self._buf.shape[0]:
            grown = np.empty((max(2 * self._buf.shape[0], self._n + k),) + self._buf.shape[1:],
                             self._buf.dtype)
            grown[:self._n] = self._buf[:self._n]
            self._buf = grown
        self._buf[self._n:self._n + k] = block
        self._n += k

    @property
    def rows(self):
        return self._buf[:self._n]


class _Corners:
    """Every corner ray cast so far, by its key on the finest grid: ``keys`` (N,) int,
    sorted, with their signatures ``sig`` (N,) int and ray sums ``T`` (N, 3), as arrays (a
    dict took a Python step per key at every lookup)."""

    def __init__(self):
        self.keys = np.zeros(0, np.int64)
        self.sig = np.zeros(0, np.int64)
        self.T = np.zeros((0, 3))

    def __len__(self):
        return self.keys.shape[0]

    def missing(self, keys):
        """The sorted unique ``keys`` (k,) that are not stored yet."""
        at = np.searchsorted(self.keys, keys)
        have = at < self.keys.shape[0]
        have[have] = self.keys[at[have]] == keys[have]
        return keys[~have]

    def add(self, keys, sig, T):
        """Store new ``keys`` (sorted, unique, none stored) with their ``sig``, ``T``."""
        at = np.searchsorted(self.keys, keys)
        self.keys = np.insert(self.keys, at, keys)
        self.sig = np.insert(self.sig, at, np.asarray(sig, np.int64))
        self.T = np.insert(self.T, at, T, axis=0)

    def index(self, keys):
        """Rows of stored ``keys`` (any shape)."""
        return np.searchsorted(self.keys, keys)


def integrate_rays(cast, frame: RayFrame, tolerance: float, *, volume_only=False,
                   gauss_points=GAUSS_POINTS, max_rays=None, progress=None,
                   fixed_errors=None, singular=True, probes=None,
                   footprints=None, face_planar=None, threads=None,
                   refit=None) -> QuadratureResult:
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
        Relative tolerance (see the module's docstring); the stopping test is on the
        propagated estimates, with what ``fixed_errors`` leave of it (less
        ``MASSPROPS_BUDGET_MARGIN``, at least ``MASSPROPS_QUADRATURE_FLOOR``).
    volume_only : bool
        Control only the volume's error (the other moments are still returned).
    gauss_points : int
    max_rays : int, optional
        Stop refining past this many rays (the result then says ``converged=False``).
    progress : callable, optional
        ``progress(rays, estimate / target)`` after every round.
    fixed_errors : (10,) float, optional
        Moment bounds of budget terms known before casting (the fit term): they count
        against the tolerance, so the quadrature gets what they leave.
    singular : bool
        Correct cells that hold one kink or fold with a model of it
        (:func:`_singular_corrections`); needs ``ncross`` from ``cast``.
    probes : ((m,) float, (m,) float), optional
        Plane points beside the solid's edges (:func:`edge_probes`), cast once: a leaf
        holding one whose structure none of its value rays has is charged for it.
    footprints : ((f, 4) float, (f,) int), optional
        Boxes ``a0, a1, b0, b1`` on the plane that hold the projections of the solid's
        surface, each with the face it belongs to (:func:`footprints`).  Without them
        every fold on a conic is charged its difference from the line model; with them,
        only those whose cell a face none of its rays crosses may reach.
    face_planar : (F,) bool, optional
        Which faces (the caster's face indices) are planes (:func:`_planar_faces`): a
        kink side that crosses planes only is modelled even where its rays cannot pin its
        curvature (T0 is linear there).
    threads : int, optional
        Threads for the cells' kink and fold corrections (None: one; with more, they also
        run beside the search for hidden structure); the result does not depend on it.
    refit : ((10,) float, float), optional
        The fit term's moment bounds and the most of the tolerance it may take: past it,
        :class:`_FitTooCoarse` is raised once the base cells give the volume and inertia
        it is measured against (before the edge probes and any refinement).

    Returns
    -------
    QuadratureResult
    """
    n = int(gauss_points)
    fixed = np.zeros(10) if fixed_errors is None else np.abs(np.asarray(fixed_errors, float))
    child_factor = tolerances.MASSPROPS_CHILD_ERROR_FACTOR
    gx, gw = _gauss(n)
    hidden_share = _hidden_share(gx)  # (children's corner probes, boundary probes, lazy)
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
    bare_level = tolerances.MASSPROPS_UNMODELLED_LEVELS - int(round(math.log2(max(nx, ny))))
    if max_rays is None:
        max_rays = tolerances.MASSPROPS_MAX_RAYS
    # No ray's spans add up to more than this
    chord = frame.max_chord
    # Per-ray bound for an inconsistent ray: its whole box chord, at |t| <= tmax (t about c)
    tmax = max(abs(frame.t_hi), abs(frame.t_lo))

    # Cell store, sized for the ray budget (a cell casts n*n rays), up to a cap
    cap = min(max_rays // (n * n) + 4 * nx * ny, _ROWS_CAP)
    lvl_l, ci_l, cj_l = _Rows(cap), _Rows(cap), _Rows(cap)
    # per cell: its rays' signatures (k, n*n), corners' (k, 4), ray sums (k, n*n, 3)
    sigf_l, csig_l, Tf_l = _Rows(cap), _Rows(cap), _Rows(cap)
    ray_l = []      # per evaluation: a, b, ncross, weights, faces (k, n*n, ...), rect (k, 4)
    use_model = [bool(singular)]
    gq, gqw = _gauss(tolerances.MASSPROPS_MODEL_GAUSS)
    Q_l, B_l, uni_l, sig_l = _Rows(cap), _Rows(cap), _Rows(cap), _Rows(cap)
    counts = {"rays": 0, "inconsistent": 0, "repaired": 0, "singular": 0, "kink": 0, "fold": 0,
              "hidden": 0, "reasons": np.zeros(len(_REASONS), np.int64),
              "bad_area": 0.0, "plane_area": float(span[0] * span[1])}

    foot = None
    if footprints is not None:
        fb, ff = footprints
        foot = _footprint_index(np.asarray(fb, float).reshape(-1, 4),
                                np.asarray(ff, np.int64).ravel(), frame)

    corners = _Corners()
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
        keys = _corner_keys(lvl, ci, cj, top, kmul)
        new = np.unique(keys.ravel())
        new = corners.missing(new)
        ca = frame.lo[0] + (new // kmul) * (span[0] / (nx * 2.0 ** top))
        cb = frame.lo[1] + (new % kmul) * (span[1] / (ny * 2.0 ** top))
        res = cast(np.concatenate([a, ca]), np.concatenate([b, cb]))
        m = a.shape[0]
        corners.add(new, res.sig[m:], res.T[m:])
        csig = corners.sig[corners.index(keys)]
        counts["rays"] += a.shape[0] + new.shape[0]
        counts["inconsistent"] += res.inconsistent
        counts["repaired"] += res.repaired
        if getattr(res, "reasons", None) is not None:
            counts["reasons"] = counts["reasons"] + res.reasons
        nc = getattr(res, "ncross", None)
        fs = getattr(res, "faces", None)
        if nc is None or fs is None:
            use_model[0] = False    # a caster without crossing counts: no models
        res.T, res.sig, res.bad, res.bounds = (res.T[:m], res.sig[:m], res.bad[:m],
                                               res.bounds[:m])
        w = (np.outer(ha * hb, pw)).ravel()
        # the plane area the inconsistent value rays stand for (their rule weights)
        counts["bad_area"] += float(w[res.bad].sum())
        _check_consistent(counts)
        Q = _cell_sums(a, b, np.ascontiguousarray(res.T), w, n * n, False)
        # Error integrands: 3 chip/Newton terms, then the inconsistent-ray term
        B = _cell_bound_sums(a, b, np.ascontiguousarray(res.bounds),
                             np.ascontiguousarray(res.bad, dtype=np.bool_),
                             np.array([chord, chord * tmax, chord * tmax * tmax]), w, n * n)
        sig = res.sig.reshape(k, n * n)
        uni = np.all(sig == sig[:, :1], axis=1) & np.all(csig == sig[:, :1], axis=1)
        start = len(lvl_l)
        lvl_l.append(lvl)
        ci_l.append(ci)
        cj_l.append(cj)
        Q_l.append(Q)
        B_l.append(B)
        uni_l.append(uni)
        sig_l.append(sig[:, 0].copy())
        sigf_l.append(sig)
        Tf_l.append(res.T.reshape(k, n * n, 3))
        csig_l.append(csig)
        if use_model[0]:
            rect = np.column_stack([frame.lo[0] + ci * ha, frame.lo[0] + (ci + 1) * ha,
                                    frame.lo[1] + cj * hb, frame.lo[1] + (cj + 1) * hb])
            # (the rays' sums and signatures are in Tf_l, sigf_l)
            ray_l.append((a.reshape(k, n * n), b.reshape(k, n * n),
                          np.asarray(nc[:m]).reshape(k, n * n), w.reshape(k, n * n),
                          np.asarray(fs[:m]).reshape(k, n * n, -1), rect))
        return np.arange(start, start + k)

    # Round 0: base cells
    I, J = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    frontier = evaluate(np.zeros(nx * ny, np.int64), I.ravel(), J.ravel())
    # The base cells' moments: what the tolerance is measured against (the edge probes
    # below add no cell)
    Q0 = Q_l.rows.sum(axis=0)
    box_volume = float(np.prod(frame.hi - frame.lo)) * (frame.t_hi - frame.t_lo)
    has_volume = Q0[0] > tolerances.MASSPROPS_MIN_VOLUME_REL * box_volume
    scale = _moment_scales(Q0, frame, volume_only)
    # Is the fit close enough for the tolerance?  (An empty solid is refused below)
    if refit is not None and has_volume:
        r_fit = _budget_ratio(Q0, np.abs(refit[0]), frame, scale, tolerance, volume_only)
        if r_fit > refit[1]:
            raise _FitTooCoarse(r_fit, counts["rays"])
    # Edge probes, cast once (an inconsistent one is left out: it says nothing)
    edge_pr = None
    if probes is not None and len(probes[0]):
        pa, pb = (np.asarray(x, float) for x in probes)
        pres = cast(pa, pb)
        counts["rays"] += pa.shape[0]
        good = ~np.asarray(pres.bad, bool)
        fine = 2.0 ** top
        gi = np.clip(np.floor((pa - frame.lo[0]) / span[0] * nx * fine), 0, nx * fine - 1)
        gj = np.clip(np.floor((pb - frame.lo[1]) / span[1] * ny * fine), 0, ny * fine - 1)
        edge_pr = (_morton(gi[good].astype(np.int64), gj[good].astype(np.int64)),
                   np.asarray(pres.sig)[good], np.asarray(pres.T)[good])
    if not has_volume:
        raise EmptySolidError(
            f"its first {counts['rays']} rays find no volume inside it (volume "
            f"{Q0[0]:.3g}, of a {box_volume:.3g} box): coincident faces, a sheet, or a "
            f"solid too thin for them, whose mass properties are not defined")

    # The corners-and-centre rule on a cell: weights 1/12 of its area at each corner and
    # 2/3 at its centre, exact to degree 3 (the Gauss rule's middle node is the centre)
    # (an even rule has no centre node: then the Gauss difference alone)
    mid = (n // 2) * n + n // 2 if n % 2 else -1
    cw = np.array([1.0, 1.0, 1.0, 1.0, 8.0]) / 12.0

    def corner_rule(cells):
        """(k, 10) float: the corners-and-centre rule's moments on stored ``cells``."""
        lv, ci, cj = lvl_l.rows[cells], ci_l.rows[cells], cj_l.rows[cells]
        ha = span[0] / (nx * 2.0 ** lv)
        hb = span[1] / (ny * 2.0 ** lv)
        ox = np.array([0.0, 1.0, 0.0, 1.0, 0.5])
        oy = np.array([0.0, 0.0, 1.0, 1.0, 0.5])
        a = (frame.lo[0] + (ci[:, None] + ox[None]) * ha[:, None]).ravel()
        b = (frame.lo[1] + (cj[:, None] + oy[None]) * hb[:, None]).ravel()
        keys = _corner_keys(lv, ci, cj, top, kmul)
        T = np.concatenate([corners.T[corners.index(keys)],
                            Tf_l.rows[cells][:, mid][:, None]], axis=1)
        w = (np.outer(ha * hb, cw)).ravel()
        return _cell_sums(a, b, np.ascontiguousarray(T.reshape(-1, 3)), w, 5, False)

    def could_matter(level):
        """Whether a cell at ``level`` (array) could hold more than the volume's tolerance:
        its whole content, area x the box's chord."""
        return span[0] * span[1] / (nx * ny * 4.0 ** level) * chord > tolerance * scale[0]

    # What the budget terms known up front leave the quadrature (propagated like the
    # reported estimates), but never less than the floor share, of the tolerance or, where
    # those terms alone exceed it (a CAD model with gaps at its edges: the solid is not
    # defined more closely), of them
    r_fix = _budget_ratio(Q0, fixed, frame, scale, tolerance, volume_only)
    q_share = max(tolerances.MASSPROPS_QUADRATURE_FLOOR * max(1.0, r_fix),
                  (1.0 - tolerances.MASSPROPS_BUDGET_MARGIN) - r_fix)

    # Leaves: cell id, children ids (4,), error (10,), value (10,)
    leaf_cell = np.zeros(0, np.int64)
    leaf_kids = np.zeros((0, 4), np.int64)
    leaf_err = np.zeros((0, 10))
    leaf_val = np.zeros((0, 10))
    leaf_force = np.zeros(0, bool)
    leaf_sd = np.zeros((0, 10))
    leaf_unc = np.zeros((0, 10))
    leaf_same = np.zeros(0, bool)
    leaf_kind = np.zeros(0, np.int64)
    leaf_phid = np.zeros(0, bool)
    leaf_pdT = np.zeros((0, 3))
    leaf_B = np.zeros((0, 4, 10))   # the error integrands of the value's rays
    leaf_lazy = np.zeros(0, bool)   # valued by its own rule (its children not cast)
    lazy_factor = tolerances.MASSPROPS_LAZY_ERROR_FACTOR
    lazy_level = tolerances.MASSPROPS_LAZY_LEVELS - int(round(math.log2(max(nx, ny))))
    rounds = 0
    converged = False
    deepest = 0
    while True:
        rounds += 1
        # Test the frontier: evaluate its children
        L = lvl_l.rows[frontier]
        CI = ci_l.rows[frontier]
        CJ = cj_l.rows[frontier]
        kl = np.repeat(L + 1, 4)
        kI = (2 * CI[:, None] + np.array([0, 0, 1, 1])[None]).ravel()
        kJ = (2 * CJ[:, None] + np.array([0, 1, 0, 1])[None]).ravel()
        kids = evaluate(kl, kI, kJ).reshape(-1, 4)
        if L.size:
            deepest = max(deepest, int(L.max()) + 1)
        Qall = Q_l.rows
        Ball = B_l.rows
        uni = uni_l.rows
        sig0 = sig_l.rows
        val = Qall[kids].sum(axis=1)
        Qf = Qall[frontier]
        model_kind = np.zeros(frontier.shape[0], np.int64)
        # |Q_cell - sum Q_children| estimates the cell rule's error; the children's sum
        # (the value used) is charged the fraction of it that its own error is
        # asymptotically (MASSPROPS_CHILD_ERROR_FACTOR)
        same = uni[frontier] & np.all(uni[kids], axis=1) & np.all(
            sig0[kids] == sig0[frontier][:, None], axis=1)
        # With threads, the cells' kink and fold models (compiled, GIL-free) run on one of
        # their own while this one finds the structure that no value ray sees, which does
        # not depend on them (the same bits either way)
        modelling = None
        sel = np.zeros(0, np.int64)
        if use_model[0]:
            sel = np.flatnonzero(~same)
            if sel.size:
                args = (ray_l, sigf_l.rows, Tf_l.rows, frontier[sel], kids[sel], gq, gqw, foot)
                kw = {"face_planar": face_planar, "threads": threads}
                if threads is not None and threads > 1:
                    bg = ThreadPoolExecutor(1)
                    modelling = bg.submit(_correct, *args, **kw)
                    bg.shutdown(wait=False)
                else:
                    modelling = Future()
                    modelling.set_result(_correct(*args, **kw))
        # Child-corner rays that no value ray agrees with (fixed once the children are
        # cast; a leaf whose rays and corners all agree has none)
        phid = np.zeros(frontier.shape[0], bool)
        pdT = np.zeros((frontier.shape[0], 3))
        ns = np.flatnonzero(~same)
        if ns.size:
            phid[ns], pdT[ns] = _probe_hidden(kids[ns], L[ns], ci_l.rows, cj_l.rows,
                                              sigf_l.rows, csig_l.rows, Tf_l.rows, corners,
                                              top, kmul)
        leaf_phid = np.concatenate([leaf_phid, phid])
        leaf_pdT = np.concatenate([leaf_pdT, pdT])
        leaf_cell = np.concatenate([leaf_cell, frontier])
        leaf_kids = np.concatenate([leaf_kids, kids])
        leaf_lazy = np.concatenate([leaf_lazy, np.zeros(frontier.shape[0], bool)])
        # Structure that no value ray sees, charged (the boundary part is recomputed every
        # round: neighbours' finer corner rays appear)
        lv = lvl_l.rows[leaf_cell]
        # (splitting a tested leaf casts two levels below it, a lazy one's one level)
        can = lv + np.where(leaf_lazy, 1, 2) <= max_level
        edge_h = None if edge_pr is None else _edge_probe_hidden(
            leaf_cell, leaf_kids, lv, ci_l.rows, cj_l.rows, sigf_l.rows, Tf_l.rows, top,
            edge_pr)
        hidden, charge = _hidden_structure(
            leaf_cell, leaf_kids, lv, ci_l.rows, cj_l.rows, sigf_l.rows, csig_l.rows,
            Tf_l.rows, corners, top, kmul, frame, span, nx, ny, hidden_share,
            probe=(leaf_phid, leaf_pdT), edge=edge_h, own=leaf_lazy)
        # the error integrands of the rays in use, per leaf (its children's)
        leaf_B = np.concatenate([leaf_B, Ball[kids].sum(axis=1)])
        if modelling is not None:
            co, ck, un, model_kind[sel] = modelling.result()
            counts["singular"] += sel.size
            counts["kink"] += int((model_kind == 1).sum())
            counts["fold"] += int((model_kind == 2).sum())
            Qf = Qf.copy()
            Qf[sel] += co
            val[sel] += ck
        err = child_factor * np.abs(Qf - val)
        unc_f = np.zeros_like(err)
        bare = np.zeros(frontier.shape[0], bool)  # several groups, no kink or fold model
        if use_model[0] and sel.size:
            err[sel] += un
            unc_f[sel] = un
            bare[sel[model_kind[sel] == 0]] = True
        # A step (two groups whose chords do not meet: a wall along the rays) converges at
        # first order, the children's error half the parent's: charged at its own factor
        nb = np.flatnonzero(bare)
        if nb.size:
            fc, kc = frontier[nb], kids[nb]
            # A second, independent difference: in each child that sees more than one
            # structure, its corners and centre as a degree-3 rule against its own 3 x 3
            # rule, summed over those children.  Over structure the cell's 3 x 3 rule can
            # agree with the children's sum by accident, and the greedy refinement keeps
            # exactly such leaves (hemisphere grazed along its base: a leaf holding the
            # rim's sliver, 2.4e-7 of the volume off on an estimate of 3.3e-10); two
            # comparisons on different points rarely both do
            if mid >= 0:
                kf = kc.ravel()
                mixed = ~uni_l.rows[kf]    # its rays or corners see more than one structure
                d2 = np.abs(corner_rule(kf) - Q_l.rows[kf]) * mixed[:, None]
                err[nb] = np.maximum(err[nb], child_factor * d2.reshape(nb.size, 4, 10).sum(axis=1))
            sg = np.concatenate([sigf_l.rows[fc], sigf_l.rows[kc].reshape(nb.size, -1)], axis=1)
            t0 = np.concatenate([Tf_l.rows[fc][:, :, 0],
                                 Tf_l.rows[kc][:, :, :, 0].reshape(nb.size, -1)], axis=1)
            step = _step_cells(sg.astype(np.int64), np.ascontiguousarray(t0))
            err[nb[step]] *= tolerances.MASSPROPS_STEP_ERROR_FACTOR / child_factor
        # inconsistent rays in the children (the values used) are charged to the cell
        err = err + Ball[kids, 3].sum(axis=1)
        # (either only while its whole content, area x the box's chord, could still exceed
        # the volume's tolerance: a coarse tolerance does not need them)
        big = could_matter(L)
        force = (~same & (L + 1 < struct_level) & big) | (bare & (L + 1 < bare_level) & big)
        leaf_err = np.concatenate([leaf_err, err])
        leaf_val = np.concatenate([leaf_val, val])
        leaf_force = np.concatenate([leaf_force, force])
        leaf_sd = np.concatenate([leaf_sd, Qf - val])
        leaf_unc = np.concatenate([leaf_unc, unc_f])
        leaf_same = np.concatenate([leaf_same, same])
        leaf_kind = np.concatenate([leaf_kind, model_kind])
        leaf_err_all = leaf_err + charge
        # Scaled errors and the greedy choice
        s = (leaf_err_all / scale).max(axis=1)
        total = s.sum()
        # The stopping test is on the propagated estimates (what is reported): the
        # quadrature and inconsistent-ray terms plus the Newton term of the rays in use
        r_q = _budget_ratio(leaf_val.sum(axis=0),
                            leaf_err_all.sum(axis=0) + leaf_B[:, 2].sum(axis=0),
                            frame, scale, tolerance, volume_only)
        if progress is not None:
            progress(counts["rays"], r_q / q_share)
        # A leaf charged for hidden structure is split regardless, as an unmodelled one
        # is, while it is coarser than 2**-UNMODELLED_LEVELS of the plane and its whole
        # content could exceed the volume's tolerance: its charge takes the chord where
        # a probe saw the structure, which need not bound the chord inside it (a box's
        # corner poking into a leaf, seen at its tip: session 15's exact-solid hunt, a
        # rotated box whose two such leaves held 2.2e-7 of the volume each on charges of
        # 2.5e-9)
        # (by its value rays' level: its children's, or a lazy leaf's own)
        hforce = hidden & (lv + np.where(leaf_lazy, 0, 1) < bare_level) & could_matter(lv)
        force_now = leaf_force | hforce
        split = force_now & can
        if r_q <= q_share and not split.any():
            converged = True
            break
        if r_q > q_share:
            rest = np.where(split, 0.0, s)
            order = np.lexsort((leaf_cell, -rest))   # largest first, ties by cell id
            cum = rest.sum() - np.cumsum(rest[order])
            # split the largest until what remains is at most MASSPROPS_SPLIT_GOAL of
            # what the budget allows (the propagated ratio is about proportional to the
            # scaled sum)
            goal = tolerances.MASSPROPS_SPLIT_GOAL * total * q_share / r_q
            need = np.searchsorted(-cum, -goal, side="left") + 1
            pick = order[:need]
            split[pick[can[pick]]] = True
        if not split.any():
            break
        # ray budget: a split leaf casts at most its 4 children's 16 grandchildren (fewer
        # where children are lazy; plus corners), a split lazy leaf its 4 children; past
        # the budget only the largest (forced ones first) are split, and a round at most
        # doubles the rays cast so far (an aggressive round far from the target spends on
        # leaves a later round would not pick)
        allowed = min(max_rays - counts["rays"], counts["rays"])
        cost = np.where(leaf_lazy, 4, 16) * (n * n)
        if int(cost[split].sum()) > allowed:
            cand = np.flatnonzero(split)
            pri = np.where(force_now[cand], np.inf, s[cand])
            oc = cand[np.lexsort((leaf_cell[cand], -pri))]
            split[:] = False
            split[oc[np.cumsum(cost[oc]) <= allowed]] = True
            if not split.any():
                break
        # A split leaf's children are tested next (their own children cast); a lazy leaf
        # split is itself tested
        new = leaf_kids[split & ~leaf_lazy].ravel()
        retest = leaf_cell[split & leaf_lazy]
        frontier = np.concatenate([new, retest])
        keep = ~split
        leaf_cell, leaf_kids = leaf_cell[keep], leaf_kids[keep]
        leaf_err, leaf_val, leaf_force = leaf_err[keep], leaf_val[keep], leaf_force[keep]
        leaf_sd, leaf_same, leaf_unc = leaf_sd[keep], leaf_same[keep], leaf_unc[keep]
        leaf_kind = leaf_kind[keep]
        leaf_phid, leaf_pdT, leaf_B = leaf_phid[keep], leaf_pdT[keep], leaf_B[keep]
        leaf_lazy = leaf_lazy[keep]
        # Lazy leaves: a new child whose own rays and corners all see one structure, at
        # least 2**-LAZY_LEVELS of the plane fine, is valued by its own 3 x 3 rule, its
        # error the difference from its corners-and-centre rule (the lower degree's error,
        # above the 3 x 3 rule's where the chord is smooth); its children are cast only
        # if that matters (a split; forced while coarse where a ray on its boundary sees
        # another structure)
        if mid >= 0 and new.size:
            to_lazy = (uni_l.rows[new] & (sig_l.rows[new] != -1)
                       & (lvl_l.rows[new] >= lazy_level))
            lz = new[to_lazy]
            if lz.size:
                frontier = np.concatenate([new[~to_lazy], retest])
                cc = corner_rule(lz)
                Ql, Bl = Q_l.rows[lz], B_l.rows[lz]
                nz = lz.shape[0]
                leaf_cell = np.concatenate([leaf_cell, lz])
                leaf_kids = np.concatenate([leaf_kids, np.repeat(lz[:, None], 4, axis=1)])
                leaf_err = np.concatenate([leaf_err, lazy_factor * np.abs(Ql - cc) + Bl[:, 3]])
                leaf_val = np.concatenate([leaf_val, Ql])
                leaf_force = np.concatenate([leaf_force, np.zeros(nz, bool)])
                leaf_sd = np.concatenate([leaf_sd, cc - Ql])
                leaf_same = np.concatenate([leaf_same, np.ones(nz, bool)])
                leaf_unc = np.concatenate([leaf_unc, np.zeros((nz, 10))])
                leaf_kind = np.concatenate([leaf_kind, np.zeros(nz, np.int64)])
                leaf_phid = np.concatenate([leaf_phid, np.zeros(nz, bool)])
                leaf_pdT = np.concatenate([leaf_pdT, np.zeros((nz, 3))])
                leaf_B = np.concatenate([leaf_B, Bl])
                leaf_lazy = np.concatenate([leaf_lazy, np.ones(nz, bool)])
    leaf_err = leaf_err_all if leaf_err_all.shape[0] == leaf_err.shape[0] else leaf_err
    counts["hidden"] = int(hidden.sum()) if hidden.shape[0] == leaf_err.shape[0] else 0
    parts = {"charge": (charge.sum(axis=0) if charge.shape[0] == leaf_err.shape[0]
                        else np.zeros(10)),
             "model": leaf_unc.sum(axis=0),
             "difference": (np.where(leaf_lazy, lazy_factor, child_factor)[:, None]
                            * np.abs(leaf_sd)).sum(axis=0)}
    order = np.argsort(leaf_cell, kind="stable")  # fixed reduction order
    moments = leaf_val[order].sum(axis=0)
    errors = {
        "quadrature": leaf_err[order].sum(axis=0) - leaf_B[order, 3].sum(axis=0),
        "fixed_point": leaf_B[order, 0].sum(axis=0),
        "result_size": leaf_B[order, 1].sum(axis=0),
        "newton": leaf_B[order, 2].sum(axis=0),
        "inconsistent": leaf_B[order, 3].sum(axis=0),
    }
    errors["quadrature"] = np.maximum(errors["quadrature"], 0.0)
    lc = leaf_cell[order]
    leaves = (lvl_l.rows[lc], ci_l.rows[lc], cj_l.rows[lc], nx, ny)
    return QuadratureResult(moments, errors, counts["rays"], leaf_cell.shape[0], rounds,
                            counts["inconsistent"], counts["repaired"], converged, deepest,
                            leaves, leaf_val[order], leaf_err[order], leaf_sd[order],
                            leaf_same[order],
                            (counts["singular"], counts["kink"], counts["fold"],
                             counts["hidden"]), parts, leaf_kind[order],
                            (hidden[order] if hidden.shape[0] == order.shape[0]
                             else np.zeros(order.shape[0], bool)), leaf_lazy[order])


def _corner_keys(lvl, ci, cj, top, kmul):
    """(..., 4) int: the keys of the corners (0, 0), (1, 0), (0, 1), (1, 1) of cells
    ``ci, cj`` at levels ``lvl`` (arrays of one shape) on the finest grid, ``top`` levels
    down, as :class:`_Corners` stores them."""
    sh = (top - np.asarray(lvl))[..., None]
    return (((ci[..., None] + np.array([0, 1, 0, 1])) << sh) * kmul
            + ((cj[..., None] + np.array([0, 0, 1, 1])) << sh))


def _probe_hidden(kids, lvl, ci, cj, sigf, csig, Tf, corners, top, kmul):
    """The child-corner part of :func:`_hidden_structure` for leaves with children
    ``kids`` (m, 4) at levels ``lvl`` (m,): which leaves a child's corner ray sees a
    signature that none of their value rays has, and per ray sum the largest (over such
    probes) smallest difference to a value ray, ``dT`` (m, 3).  It depends only on the
    leaf's own rays, so it is computed once, when the leaf is made.

    Returns
    -------
    hidden : (m,) bool
    dT : (m, 3) float
    """
    m = kids.shape[0]
    hidden = np.zeros(m, bool)
    dT = np.zeros((m, 3))
    blk = 2048
    for st in range(0, m, blk):
        sl = slice(st, min(m, st + blk))
        kk = kids[sl]
        k = kk.shape[0]
        vals = sigf[kk].reshape(k, -1)                          # (k, 4 r)
        vT = Tf[kk].reshape(k, -1, 3)
        probes = csig[kk].reshape(k, -1)                         # (k, 16)
        seen = (probes[:, :, None] == vals[:, None, :]).any(axis=2)
        hid = ~seen.all(axis=1)
        if hid.any():
            ii = np.flatnonzero(hid)
            # the children's corner keys, as evaluate made them
            L = np.broadcast_to((lvl[sl][ii] + 1)[:, None], (ii.size, 4))
            keys = _corner_keys(L, ci[kk[ii]], cj[kk[ii]], top, kmul).reshape(ii.size, -1)
            pT = corners.T[corners.index(keys.ravel())].reshape(ii.size, -1, 3)
            dT[st + ii] = _probe_differences(pT, np.ascontiguousarray(vT[ii]), seen[ii])
            hidden[st + ii] = True
    return hidden, dT


@njit(cache=True, nogil=True)
def _probe_differences(pT, vT, seen):
    """(i, 3): per leaf and ray sum, the largest over its unseen probes ``pT`` (i, p, 3)
    (``seen`` (i, p) False) of the smallest |difference| to a value ray ``vT`` (i, v, 3);
    0 with none.  (Only subtractions, abs, min and max: the bits of the numpy broadcast it
    replaces, without its (i, p, v, 3) temporary.)"""
    n, npr, nv = pT.shape[0], pT.shape[1], vT.shape[1]
    out = np.zeros((n, 3))
    for i in range(n):
        for q in range(npr):
            if seen[i, q]:
                continue
            for c in range(3):
                best = np.inf
                x = pT[i, q, c]
                for v in range(nv):
                    dd = abs(x - vT[i, v, c])
                    if dd < best:
                        best = dd
                if best > out[i, c]:
                    out[i, c] = best
    return out


def edge_probes(source, patches: PatchSet, frame: RayFrame, tolerance: float):
    """Plane points ``(a, b)`` beside the projections of a solid's edges: where any feature
    of it begins.

    A feature that no ray of the quadtree crosses (a hole or a sealed void between the
    rays, a slot along them) leaves no trace in its rules, its estimates or its structure
    tests, whatever the tolerance; but every such feature is bounded by edges of the
    B-rep, and right beside an edge, on its side, lies inside the feature.  So the plane
    points a distance ``MASSPROPS_PROBE_OFFSET_REL`` of the diagonal from the edge's
    projection, on both sides, are cast once as probes
    (:func:`_edge_probe_hidden`): a leaf holding a probe whose structure none of its
    value rays has is charged for it, like a corner probe, and split if that matters.

    The edges are the faces' trim loops (``source.faces``, in each face's (u, v), taken
    through the fitted patches); for a raw patch set without faces, the patches' own
    boundary curves.  Points (at the middles of segments spread along a loop by 3-D
    length) are :func:`_probe_spacing` apart along its projection, at least
    ``MASSPROPS_PROBES_PER_LOOP`` per loop, fewer everywhere where there would be more
    than ``MASSPROPS_PROBES_MAX`` in all.

    Parameters
    ----------
    source : Model or PatchSet
        The solid as :func:`solidray.grouping.spans` takes it (its ``faces``, if any).
    patches : PatchSet
    frame : RayFrame
    tolerance : float
        The relative mass tolerance (sets the spacing, :func:`_probe_spacing`).

    Returns
    -------
    a, b : (m,) float
    """
    from .bezier import patch_derivatives

    cp = patches.control_points
    pm = patches.param_map
    faces = getattr(source, "faces", None)
    seg0, seg1 = [], []     # 3-D ends of the edge segments probed
    per = tolerances.MASSPROPS_PROBES_PER_LOOP
    if faces:
        loops = []
        for f in faces:
            sl = f.patch_slice
            idx = np.arange(sl.start, sl.stop)
            if idx.size == 0:
                continue
            for lp in f.loops:
                if lp.shape[0] >= 3:
                    loops.append((idx, np.asarray(lp, float)))
        spacing = _probe_spacing(frame, tolerance)
        pts = []
        for idx, lp in loops:
            # the loop's points in 3-D through the patch holding each (u, v): a face's
            # patches are a tensor grid in its (u, v), so two sorted searches find it
            box = pm[idx]
            ug = np.unique(np.concatenate([box[:, 0], box[:, 1]]))
            vg = np.unique(np.concatenate([box[:, 2], box[:, 3]]))
            cell = np.full((ug.size, vg.size), -1, np.int64)
            cell[np.searchsorted(ug, box[:, 0]), np.searchsorted(vg, box[:, 2])] = np.arange(
                idx.size)
            u, v = lp[:, 0], lp[:, 1]
            i = np.clip(np.searchsorted(ug, u, side="right") - 1, 0, max(ug.size - 2, 0))
            j = np.clip(np.searchsorted(vg, v, side="right") - 1, 0, max(vg.size - 2, 0))
            k = cell[i, j]
            if (k < 0).any():
                continue
            pk = box[k]
            s_ = np.clip((u - pk[:, 0]) / np.where(pk[:, 1] > pk[:, 0], pk[:, 1] - pk[:, 0], 1.0),
                         0.0, 1.0)
            t_ = np.clip((v - pk[:, 2]) / np.where(pk[:, 3] > pk[:, 2], pk[:, 3] - pk[:, 2], 1.0),
                         0.0, 1.0)
            pts.append(patch_derivatives(cp, s_, t_, idx[k])[0])
        # Segments spread along each loop by 3-D length: one per probe spacing of its
        # projected length (at least MASSPROPS_PROBES_PER_LOOP), fewer everywhere where
        # that passes MASSPROPS_PROBES_MAX in all
        e12 = frame.axes[:2].T
        lens = [np.linalg.norm(np.diff(P @ e12, axis=0), axis=1).sum() for P in pts]
        want = np.array([max(per, math.ceil(x / spacing)) for x in lens], float)
        cap = tolerances.MASSPROPS_PROBES_MAX / 2.0
        if want.sum() > cap:
            want = np.maximum(2.0, np.floor(want * cap / want.sum()))
        for P, nw in zip(pts, want.astype(np.int64)):
            L = np.linalg.norm(np.diff(P, axis=0), axis=1)
            cum = np.concatenate([[0.0], np.cumsum(L)])
            if not cum[-1] > 0.0:
                continue
            x = (np.arange(nw) + 0.5) / nw * cum[-1]
            at = np.clip(np.searchsorted(cum, x, side="right") - 1, 0, L.size - 1)
            f = np.clip((x - cum[at]) / np.where(L[at] > 0.0, L[at], 1.0), 0.0, 1.0)[:, None]
            # (a point on the segment, and the segment's direction about it)
            pt = P[at] + f * (P[at + 1] - P[at])
            seg0.append(pt - 0.5 * (P[at + 1] - P[at]))
            seg1.append(pt + 0.5 * (P[at + 1] - P[at]))
    else:
        # each patch's four boundary curves at their middles (a curve two patches share
        # once, by its middle rounded to MASSPROPS_PROBE_DEDUP_REL of the diagonal); above
        # MASSPROPS_PROBES_DENSE_TOLERANCE every k-th of them, as the loops' spacing
        # thins (a patch set's patches are its only edges, and a coarse tolerance can
        # only be failed by a feature of many)
        n = len(cp)
        h = tolerances.MASSPROPS_PROBE_TANGENT_STEP
        ii = np.arange(n)
        for s0, t0, ds, dt in ((0.5, 0.0, h, 0.0), (0.5, 1.0, h, 0.0),
                               (0.0, 0.5, 0.0, h), (1.0, 0.5, 0.0, h)):
            S = np.full(n, s0)
            T = np.full(n, t0)
            seg0.append(patch_derivatives(cp, S - ds, T - dt, ii)[0])
            seg1.append(patch_derivatives(cp, S + ds, T + dt, ii)[0])
        P0, P1 = np.concatenate(seg0), np.concatenate(seg1)
        quantum = tolerances.MASSPROPS_PROBE_DEDUP_REL * frame.diag
        key = np.round(0.5 * (P0 + P1) / quantum).astype(np.int64)
        first = np.sort(np.unique(key, axis=0, return_index=True)[1])
        keep = min(1.0, math.sqrt(tolerances.MASSPROPS_PROBES_DENSE_TOLERANCE / tolerance),
                   tolerances.MASSPROPS_PROBES_MAX / (2.0 * max(first.size, 1)))
        first = first[::max(1, int(math.ceil(1.0 / keep)))]
        seg0, seg1 = [P0[first]], [P1[first]]
    if not seg0:
        return np.zeros(0), np.zeros(0)
    P0 = np.concatenate(seg0) - frame.center
    P1 = np.concatenate(seg1) - frame.center
    e1, e2 = frame.axes[0], frame.axes[1]
    mid = 0.5 * (P0 + P1)
    ta, tb = (P1 - P0) @ e1, (P1 - P0) @ e2
    tl = np.hypot(ta, tb)
    # (an edge along the rays projects to a point: nothing beside it to probe)
    ok = tl > tolerances.MASSPROPS_PROBE_ALONG_REL * np.linalg.norm(P1 - P0, axis=1)
    ma, mb = mid[ok] @ e1, mid[ok] @ e2
    na, nb = -tb[ok] / tl[ok], ta[ok] / tl[ok]
    delta = tolerances.MASSPROPS_PROBE_OFFSET_REL * frame.diag
    a = np.concatenate([ma + delta * na, ma - delta * na])
    b = np.concatenate([mb + delta * nb, mb - delta * nb])
    keep = (a > frame.lo[0]) & (a < frame.hi[0]) & (b > frame.lo[1]) & (b < frame.hi[1])
    return a[keep], b[keep]


def _probe_spacing(frame: RayFrame, tolerance: float) -> float:
    """Plane distance between edge probes along a loop: MASSPROPS_PROBES_PER_SPACING of
    them per value-ray spacing of the base grid's leaves (a base cell's side over
    ``2 GAUSS_POINTS``) at tolerances up to MASSPROPS_PROBES_DENSE_TOLERANCE, fewer as
    the square root of a coarser one (which only a larger feature can fail)."""
    span = frame.hi - frame.lo
    nb = tolerances.MASSPROPS_BASE_CELLS
    side = math.sqrt(span[0] * span[1] / nb)
    per = tolerances.MASSPROPS_PROBES_PER_SPACING * min(
        1.0, math.sqrt(tolerances.MASSPROPS_PROBES_DENSE_TOLERANCE / tolerance))
    return side / (2 * GAUSS_POINTS) / per


def _morton(i, j):
    """(n,) int64 Z-order keys of grid points ``(i, j)`` (non-negative, < 2**31 each)."""
    def spread(x):
        x = x.astype(np.uint64) & np.uint64(0x7FFFFFFF)
        for shift, mask in ((16, 0x0000FFFF0000FFFF), (8, 0x00FF00FF00FF00FF),
                            (4, 0x0F0F0F0F0F0F0F0F), (2, 0x3333333333333333),
                            (1, 0x5555555555555555)):
            x = (x | (x << np.uint64(shift))) & np.uint64(mask)
        return x
    return (spread(i) | (spread(j) << np.uint64(1))).astype(np.int64)


def _edge_probe_hidden(cells, kids, lvl, ci, cj, sigf, Tf, top, probes):
    """The leaves holding an edge probe (:func:`edge_probes`) whose structure none of their
    value rays has, and per ray sum the largest (over such probes) smallest difference to
    a value ray: ``(hidden (m,) bool, dT (m, 3))`` for the leaves ``cells`` (m,) with
    children ``kids`` (m, 4) at levels ``lvl`` (m,).

    ``probes`` is ``(key, sig, T)``: each probe's Z-order key on the finest grid (level
    ``top``), its signature and ray sums.  A leaf covers the keys from its corner's key
    on 4**(top - level) (the quadtree's cells are aligned to their level's grid), so one
    sorted search finds every probe's leaf.
    """
    m = cells.shape[0]
    hidden = np.zeros(m, bool)
    dT = np.zeros((m, 3))
    pkey, psig, pT = probes
    if m == 0 or pkey.shape[0] == 0:
        return hidden, dT
    sh = (top - lvl).astype(np.int64)
    start = _morton(ci[cells] << sh, cj[cells] << sh)
    order = np.argsort(start, kind="stable")
    at = np.searchsorted(start[order], pkey, side="right") - 1
    leaf = order[np.maximum(at, 0)]
    vals = sigf[kids[leaf]].reshape(leaf.shape[0], -1)
    seen = (vals == psig[:, None]).any(axis=1) | (at < 0)
    un = np.flatnonzero(~seen)
    if un.size:
        lk = leaf[un]
        vT = np.ascontiguousarray(Tf[kids[lk]].reshape(un.size, -1, 3))
        d = _probe_differences(np.ascontiguousarray(pT[un][:, None, :]), vT,
                               np.zeros((un.size, 1), bool))
        hidden[lk] = True
        np.maximum.at(dT, lk, d)
    return hidden, dT


def _hidden_structure(cells, kids, lvl, ci, cj, sigf, csig, Tf, corners, top,
                      kmul, frame, span, nx, ny, share, probe, edge=None, own=None):
    """Leaves whose value rays (their children's Gauss rays; a lazy leaf's own) miss a
    structure that a ray on
    the leaf's boundary or at a child's corner sees, and a charge for it.

    The quadrature cannot see a feature none of its rays cross, so such a leaf's estimate
    says nothing about it: a hole that only a corner ray, or only a finer neighbour's ray
    on the shared edge, passes through; a silhouette that clips a cell between its rays.
    The leaf is charged ``share`` of its area (:func:`_hidden_share`: the most a convex
    region free of value rays, holding the probe, covers) times, per ray sum T_k, the smallest difference
    between such a probe ray's T_k and any value ray's (what the unseen structure changes
    the chord by, at least there), with the moment weights at the cell's largest |a|, |b|;
    the greedy refinement then splits it if that matters.

    Parameters
    ----------
    cells : (m,) int
        The leaves' cell ids; ``kids`` (m, 4) their children's.
    lvl : (m,) int
        The leaves' levels; ``ci, cj`` (all cells,) grid indices by cell id.
    sigf : (cells, r) int
        Every cell's Gauss-ray signatures, ``Tf`` (cells, r, 3) their ray sums, ``csig``
        (cells, 4) the corners' signatures.
    corners : _Corners
        Every corner ray cast so far (signature, ray sums (3,)), by its key on the finest
        grid.
    top, kmul : int
        The finest grid's level and the key multiplier (key = gi * kmul + gj).
    frame, span, nx, ny
        The plane and its base grid.
    share : (3,) float
        Shares of a leaf's area charged when a child's corner ray, or only a boundary ray,
        sees the structure, and a boundary ray of a lazy leaf (:func:`_hidden_share`).
    probe : ((m,) bool, (m, 3) float)
        :func:`_probe_hidden` of these leaves (kept from when each leaf was made).
    edge : ((m,) bool, (m, 3) float), optional
        :func:`_edge_probe_hidden` of these leaves: an edge probe inside the leaf, charged
        the widest gap's share like a boundary ray (it can lie anywhere in the leaf).
    own : (m,) bool, optional
        Lazy leaves: their value rays are their own (``kids`` repeats the leaf), so a
        boundary or edge probe is charged the wider gap of those.

    Returns
    -------
    hidden : (m,) bool
    charge : (m, 10) float
    """
    m = cells.shape[0]
    charge = np.zeros((m, 10))
    hidden = np.zeros(m, bool)
    frac = np.zeros(m)      # share of the leaf's area charged
    if m == 0:
        return hidden, charge
    ha = span[0] / (nx * 2.0 ** lvl)
    hb = span[1] / (ny * 2.0 ** lvl)
    a0 = frame.lo[0] + ci[cells] * ha
    b0 = frame.lo[1] + cj[cells] * hb
    amax = np.maximum(np.abs(a0), np.abs(a0 + ha))
    bmax = np.maximum(np.abs(b0), np.abs(b0 + hb))
    hidden, dT = probe[0].copy(), probe[1].copy()
    frac[hidden] = share[0]
    wide = np.full(m, share[1]) if own is None else np.where(own, share[2], share[1])
    # boundary rays of value-uniform leaves
    vals0 = sigf[kids[:, 0], 0]
    allv = sigf[kids].reshape(m, -1)
    vuni = np.all(allv == vals0[:, None], axis=1) & ~hidden
    idx = np.flatnonzero(vuni)
    if idx.size and len(corners):
        keys = corners.keys
        sg = corners.sig
        gi, gj = keys // kmul, keys % kmul
        bad = np.zeros(idx.size, bool)
        sh = (top - lvl[idx]).astype(np.int64)
        i0, j0 = ci[cells[idx]] << sh, cj[cells[idx]] << sh
        i1, j1 = (ci[cells[idx]] + 1) << sh, (cj[cells[idx]] + 1) << sh
        want = vals0[idx]
        ranges = []
        for major, minor, is_i in ((gi, gj, True), (gj, gi, False)):
            if is_i:
                # (the store's own order: its keys are gi * kmul + gj, sorted)
                ks, ss = keys, sg
            else:
                kk = major * kmul + minor
                o = np.argsort(kk, kind="stable")
                ks, ss = kk[o], sg[o]
            chg = np.concatenate([[0], np.cumsum(ss[1:] != ss[:-1])])
            edges = ((i0, j0, j1), (i1, j0, j1)) if is_i else ((j0, i0, i1), (j1, i0, i1))
            for fix, lo, hi in edges:
                left = np.searchsorted(ks, fix * kmul + lo, side="left")
                right = np.searchsorted(ks, fix * kmul + hi, side="right")
                has = right > left
                ll = np.minimum(left, ks.size - 1)
                rr = np.maximum(right - 1, 0)
                differ = has & ((chg[rr] - chg[ll] != 0) | (ss[ll] != want))
                bad |= differ
                ranges.append((ks, ss, left, right, differ, is_i))
        for q in np.flatnonzero(bad):
            leaf = idx[q]
            vT = Tf[kids[leaf]].reshape(-1, 3)
            worst = np.zeros(3)
            for ks, ss, left, right, differ, is_i in ranges:
                if not differ[q]:
                    continue
                for p in range(left[q], right[q]):
                    if ss[p] != want[q]:
                        kk = ks[p]
                        key = kk if is_i else (kk % kmul) * kmul + kk // kmul
                        worst = np.maximum(worst, np.abs(corners.T[corners.index(key)]
                                                         - vT).min(axis=0))
            dT[leaf] = worst
            hidden[leaf] = True
            frac[leaf] = wide[leaf]
    if edge is not None and edge[0].any():
        eh = edge[0]
        dT[eh] = np.maximum(dT[eh], edge[1][eh])
        frac[eh] = np.maximum(frac[eh], wide[eh])
        hidden = hidden | eh
    if hidden.any():
        area = ha * hb * frac
        charge[hidden] = _bound_rows(amax[hidden], bmax[hidden], dT[hidden]) * area[hidden, None]
    return hidden, charge


def footprints(source, patches: PatchSet, frame: RayFrame):
    """Boxes on the projection plane that hold the projection of a solid's surface, each
    with its face, for :func:`integrate_rays`.

    A patch lies in the convex hull of its control points, and so does each of its
    ``_FOOT_SPLIT`` x ``_FOOT_SPLIT`` sub-patches (``_FOOT_SPLIT_FEW`` on a trimmed face of
    few patches; Bernstein subdivision of the projected points: the projection is linear), so the projection of a sub-patch lies in the box of
    its control points' projections, widened by ``MASSPROPS_FOOTPRINT_PAD_REL`` of the
    diagonal for the projection's rounding.  On a trimmed face (``source.faces``) a
    sub-patch whose (u, v) rectangle, widened by the face's trim band, neither meets a
    loop segment's box nor has its centre on the face holds no point of the face and is
    left out: the patches of a disc cover its whole square.

    Parameters
    ----------
    source : Model or PatchSet
        The solid as :func:`solidray.grouping.spans` takes it (its ``faces``, if any).
    patches : PatchSet
        The solid's patches; their ``face`` is what the caster reports (``_Cast.faces``).
    frame : RayFrame

    Returns
    -------
    box : (f, 4) float
        ``a0, a1, b0, b1``.
    face : (f,) int
    """
    cp = np.asarray(patches.control_points, float)
    pface = np.asarray(patches.face, np.int64)
    faces = getattr(source, "faces", None) or []
    # Split finer the patches of trimmed faces of few patches (a disc's one square)
    trimmed = {f for f in np.unique(pface[pface >= 0]) if not _untrimmed(faces[f])} \
        if faces else set()
    few = np.zeros(cp.shape[0], bool)
    for f in trimmed:
        rows = np.flatnonzero(pface == f)
        few[rows] = rows.size <= _FOOT_FEW
    loc = (cp - frame.center) @ frame.axes[:2].T        # (P, 4, 4, 2)
    pad = tolerances.MASSPROPS_FOOTPRINT_PAD_REL * frame.diag
    out_box, out_face = [], []
    for n, sel in ((_FOOT_SPLIT, np.flatnonzero(~few)), (_FOOT_SPLIT_FEW, np.flatnonzero(few))):
        if sel.size == 0:
            continue
        # Bernstein coefficients of a cubic on [k/n, (k+1)/n]: sub = M[k] @ coefficients
        M = np.stack([_bernstein_subinterval(k / n, (k + 1) / n) for k in range(n)])
        boxes = _sub_boxes(np.ascontiguousarray(loc[sel]), M, pad)
        keep = np.ones((sel.size, n, n), bool)
        for f in trimmed:
            rows = np.flatnonzero(pface[sel] == f)
            if rows.size:
                keep[rows] = _on_face(source, faces[f], f, patches.param_map[sel[rows]], n)
        out_box.append(boxes[keep].reshape(-1, 4))
        out_face.append(np.broadcast_to(pface[sel][:, None, None], keep.shape)[keep])
    return (np.concatenate(out_box) if out_box else np.zeros((0, 4)),
            np.concatenate(out_face).astype(np.int64) if out_face else np.zeros(0, np.int64))


def _untrimmed(face):
    """Whether a face's one loop is its patches' whole (u, v) box (so every point of its
    patches is on it)."""
    loops = [np.asarray(x, float) for x in face.loops]
    if len(loops) != 1:
        return not loops
    x = loops[0]
    u0, u1, v0, v1 = (float(t) for t in face.uv_bounds)
    area = abs(0.5 * float(np.sum(x[:-1, 0] * x[1:, 1] - x[1:, 0] * x[:-1, 1])))
    return area >= (u1 - u0) * (v1 - v0)


def _bernstein_subinterval(s0, s1):
    """(4, 4) float: the cubic Bernstein coefficients of a cubic on [s0, s1] from those on
    [0, 1] (blossoming: row i is the blossom at i copies of s1 and 3 - i of s0)."""
    out = np.zeros((4, 4))
    for i in range(4):
        args = [s1] * i + [s0] * (3 - i)
        # blossom of B_j at (x1, x2, x3): sum over the ways of choosing j of the x's
        for j in range(4):
            tot = 0.0
            for mask in range(8):
                if bin(mask).count("1") != j:
                    continue
                term = 1.0
                for b in range(3):
                    term *= args[b] if mask >> b & 1 else 1.0 - args[b]
                tot += term
            out[i, j] = tot
    return out


def _on_face(model, face, f, pm, n):
    """(r, n, n) bool: which of the n x n sub-patches of the patches with parameter maps
    ``pm`` (r, 4) of trimmed face ``f`` may hold a point of it: those whose (u, v)
    rectangle, widened by the face's trim band, meets a loop segment's box or has its
    centre on the face (a rectangle that no loop crosses is all on the face or all off
    it)."""
    loops = [np.asarray(x, float) for x in face.loops]
    seg = np.concatenate([np.column_stack([x[:-1], x[1:]]) for x in loops])
    r = pm.shape[0]
    if r * n * n * seg.shape[0] > _FOOT_TEST_MAX:
        return np.ones((r, n, n), bool)     # too many to test: all kept, only less tight
    scale = np.asarray(face.uv_scale, float)
    band = tolerances.TRIM_BAND_FACTOR * model._face_tolerances()[f]
    bu = band / scale if np.all(scale > 0.0) else np.full(2, np.inf)
    g = np.arange(n + 1) / n
    a = pm[:, 0:1] + g[None] * (pm[:, 1:2] - pm[:, 0:1])      # (r, n + 1)
    b = pm[:, 2:3] + g[None] * (pm[:, 3:4] - pm[:, 2:3])
    ua, ub = np.minimum(a[:, :-1], a[:, 1:]), np.maximum(a[:, :-1], a[:, 1:])
    va, vb = np.minimum(b[:, :-1], b[:, 1:]), np.maximum(b[:, :-1], b[:, 1:])
    shape = (r, n, n)
    rect = np.stack([np.broadcast_to(ua[:, :, None] - bu[0], shape),
                     np.broadcast_to(ub[:, :, None] + bu[0], shape),
                     np.broadcast_to(va[:, None, :] - bu[1], shape),
                     np.broadcast_to(vb[:, None, :] + bu[1], shape)], axis=-1)
    meets = _rects_meet_segments(np.ascontiguousarray(rect.reshape(-1, 4)),
                                 np.ascontiguousarray(seg))
    cu = np.broadcast_to(0.5 * (ua + ub)[:, :, None], shape).ravel()
    cv = np.broadcast_to(0.5 * (va + vb)[:, None, :], shape).ravel()
    inside = model.face_contains(np.full(cu.size, f), cu, cv)
    return (meets | inside).reshape(shape)


@njit(cache=True, nogil=True)
def _sub_boxes(loc, M, pad):
    """(p, n, n, 4) float: boxes a0, a1, b0, b1 of the n x n sub-patches of patches with
    projected control points ``loc`` (p, 4, 4, 2), their Bernstein coefficients being
    ``M[a] @ loc[p, :, :, c] @ M[b]^T`` (``M`` (n, 4, 4)), widened by ``pad``."""
    p = loc.shape[0]
    n = M.shape[0]
    out = np.empty((p, n, n, 4))
    t = np.empty((4, 4, 2))
    for q in range(p):
        for a in range(n):
            # The net on sub-interval a in u: t[i, j] = sum_k M[a, i, k] loc[q, k, j]
            t[:] = 0.0
            for i in range(4):
                for k in range(4):
                    w = M[a, i, k]
                    for j in range(4):
                        t[i, j, 0] += w * loc[q, k, j, 0]
                        t[i, j, 1] += w * loc[q, k, j, 1]
            for b in range(n):
                lo0, hi0, lo1, hi1 = np.inf, -np.inf, np.inf, -np.inf
                for i in range(4):
                    for jj in range(4):
                        x = 0.0
                        y = 0.0
                        for j in range(4):
                            w = M[b, jj, j]
                            x += w * t[i, j, 0]
                            y += w * t[i, j, 1]
                        lo0 = min(lo0, x)
                        hi0 = max(hi0, x)
                        lo1 = min(lo1, y)
                        hi1 = max(hi1, y)
                out[q, a, b, 0] = lo0 - pad
                out[q, a, b, 1] = hi0 + pad
                out[q, a, b, 2] = lo1 - pad
                out[q, a, b, 3] = hi1 + pad
    return out


@njit(cache=True, nogil=True)
def _rects_meet_segments(rect, seg):
    """(n,) bool: whether rectangle k (u0, u1, v0, v1) meets the box of some segment
    (ua, va, ub, vb)."""
    out = np.zeros(rect.shape[0], np.bool_)
    for k in range(rect.shape[0]):
        for j in range(seg.shape[0]):
            if (min(seg[j, 0], seg[j, 2]) <= rect[k, 1]
                    and max(seg[j, 0], seg[j, 2]) >= rect[k, 0]
                    and min(seg[j, 1], seg[j, 3]) <= rect[k, 3]
                    and max(seg[j, 1], seg[j, 3]) >= rect[k, 2]):
                out[k] = True
                break
    return out


#: :func:`footprints`: sub-patches per patch side; the same for the patches of a trimmed
#: face of at most _FOOT_FEW patches (a disc is one square); the most (sub-patch, loop segment) pairs tested on one face (beyond, all are kept)
_FOOT_SPLIT = 4
_FOOT_SPLIT_FEW = 16
_FOOT_FEW = 4
_FOOT_TEST_MAX = 20_000_000


def _footprint_index(box, face, frame: RayFrame, bins=64):
    """Footprints binned on a ``bins`` x ``bins`` grid of the projection rectangle:
    ``(box, face, start (G + 1,), items, lo (2,), size (2,), nbx, nby)``, the boxes of bin
    ``i * nby + j`` being ``items[start[bn]:start[bn + 1]]`` (for :func:`_unseen_faces`)."""
    lo = np.asarray(frame.lo, float)
    size = (np.asarray(frame.hi, float) - lo) / bins
    i0 = np.clip(np.floor((box[:, 0] - lo[0]) / size[0]), 0, bins - 1).astype(np.int64)
    i1 = np.clip(np.floor((box[:, 1] - lo[0]) / size[0]), 0, bins - 1).astype(np.int64)
    j0 = np.clip(np.floor((box[:, 2] - lo[1]) / size[1]), 0, bins - 1).astype(np.int64)
    j1 = np.clip(np.floor((box[:, 3] - lo[1]) / size[1]), 0, bins - 1).astype(np.int64)
    ni, nj = i1 - i0 + 1, j1 - j0 + 1
    cnt = ni * nj
    owner = np.repeat(np.arange(box.shape[0]), cnt)
    r = np.arange(owner.shape[0]) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    bn = (i0[owner] + r // nj[owner]) * bins + (j0[owner] + r % nj[owner])
    order = np.argsort(bn, kind="stable")
    start = np.searchsorted(bn[order], np.arange(bins * bins + 1))
    return (np.ascontiguousarray(box), np.ascontiguousarray(face, np.int64),
            start.astype(np.int64), owner[order].astype(np.int64), lo, size, bins, bins)


@njit(cache=True, nogil=True)
def _unseen_faces(rect, faces, box, box_face, start, items, lo, size, nbx, nby):
    """(m,) bool: whether a footprint of a face that none of cell k's rays crosses meets
    the cell ``rect[k]`` (a0, a1, b0, b1).

    ``faces (m, r, c)``: the faces the cell's rays cross, -1 padded (a ray with more than
    c crossings lists its first c: a face it crosses later counts as unseen); the
    footprints as :func:`_footprint_index` bins them.
    """
    m, r, c = faces.shape
    out = np.zeros(m, np.bool_)
    seen = np.empty(r * c, np.int64)
    for k in range(m):
        # The faces the cell's rays cross
        ns = 0
        for i in range(r):
            for j in range(c):
                f = faces[k, i, j]
                if f < 0:
                    break
                new = True
                for e in range(ns):
                    if seen[e] == f:
                        new = False
                        break
                if new:
                    seen[ns] = f
                    ns += 1
        a0, a1, b0, b1 = rect[k, 0], rect[k, 1], rect[k, 2], rect[k, 3]
        i0 = min(max(int(np.floor((a0 - lo[0]) / size[0])), 0), nbx - 1)
        i1 = min(max(int(np.floor((a1 - lo[0]) / size[0])), 0), nbx - 1)
        j0 = min(max(int(np.floor((b0 - lo[1]) / size[1])), 0), nby - 1)
        j1 = min(max(int(np.floor((b1 - lo[1]) / size[1])), 0), nby - 1)
        found = False
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                bn = i * nby + j
                for e in range(start[bn], start[bn + 1]):
                    x = items[e]
                    if (box[x, 0] > a1 or box[x, 1] < a0 or box[x, 2] > b1
                            or box[x, 3] < b0):
                        continue
                    f = box_face[x]
                    hit = False
                    for q in range(ns):
                        if seen[q] == f:
                            hit = True
                            break
                    if not hit:
                        found = True
                        break
                if found:
                    break
            if found:
                break
        out[k] = found
    return out


#: Cells below which :func:`_correct` does not split its work for the threads (a work
#: setting: the corrections are per cell, so no split changes a bit).
_CORRECT_BLOCK_MIN = 256


def _correct(ray_l, sigf, Tf, cells, kids, gx, gw, foot=None, face_planar=None,
             threads=None):
    """Singular corrections (own rule, children's rules) of ``cells`` (m,) with their
    children ``kids`` (m, 4), from the per-ray data stored by ``evaluate`` (``ray_l``: per
    evaluation, a tuple of its cells' arrays; ``sigf`` (cells, r), ``Tf`` (cells, r, 3):
    every cell's ray signatures and sums; ``foot``: :func:`_footprint_index` of the
    solid's patches, or None; ``face_planar``: :func:`_planar_faces`; ``threads``: how
    many to run the cells' corrections on, in blocks, or None for one)."""
    sizes = np.cumsum([0] + [x[0].shape[0] for x in ray_l])

    def where(idx):
        """Per evaluation holding some of ``idx``: (evaluation, rows of idx, rows there)."""
        blk = np.searchsorted(sizes, idx, side="right") - 1
        out = []
        for bi in np.unique(blk):
            sel = np.flatnonzero(blk == bi)
            out.append((bi, sel, idx[sel] - sizes[bi]))
        return out

    def gather(idx, at, j):
        out = None
        for bi, sel, rows in at:
            arr = ray_l[bi][j][rows]
            if out is None:
                out = np.empty((idx.shape[0],) + arr.shape[1:], arr.dtype)
            out[sel] = arr
        return out

    m = cells.shape[0]
    kid_idx = kids.ravel()
    at_cells, at_kids = where(cells), where(kid_idx)

    def own_and_kids(own, kk):
        kk = kk.reshape((m, 4 * kk.shape[1]) + kk.shape[2:])
        return np.ascontiguousarray(np.concatenate([own, kk], axis=1))

    ra, rb, nc, w, fs = (own_and_kids(gather(cells, at_cells, j), gather(kid_idx, at_kids, j))
                         for j in range(5))
    T = own_and_kids(Tf[cells], Tf[kid_idx])
    sig = own_and_kids(sigf[cells], sigf[kid_idx])
    rect = np.ascontiguousarray(gather(cells, at_cells, 5))
    npar = ray_l[0][0].shape[1]
    fs = fs.astype(np.int64, copy=False)
    unseen = None if foot is None else _unseen_faces(rect, fs, *foot)
    sig = sig.astype(np.int64, copy=False)
    nc = nc.astype(np.int64, copy=False)

    def run(lo, hi):
        return _singular_corrections(ra[lo:hi], rb[lo:hi], T[lo:hi], sig[lo:hi], nc[lo:hi],
                                     fs[lo:hi], w[lo:hi], rect[lo:hi], npar, gx, gw,
                                     tolerances.MASSPROPS_MODEL_DET_MIN,
                                     tolerances.MASSPROPS_MODEL_PIVOT_MIN,
                                     unseen=None if unseen is None else unseen[lo:hi],
                                     face_planar=face_planar)

    # Each cell's correction is its own: blocks of cells on the threads give the same bits
    nt = 1 if threads is None else min(int(threads), m // _CORRECT_BLOCK_MIN)
    if nt < 2:
        return run(0, m)
    cuts = [m * i // nt for i in range(nt + 1)]
    with ThreadPoolExecutor(nt) as pool:
        parts = list(pool.map(run, cuts[:-1], cuts[1:]))
    return tuple(np.concatenate([part[j] for part in parts]) for j in range(4))


def _budget_ratio(Q, dm, frame: RayFrame, scale, tolerance, volume_only) -> float:
    """The largest of (volume, centre, inertia) propagated error bound over its tolerance.

    ``Q`` (10,) moments, ``dm`` (10,) their absolute error bounds, ``scale`` from
    :func:`_moment_scales` (V at 0, the largest principal moment at 4).
    """
    e = moments_to_properties(Q, frame, 1.0, dm)
    r = e["volume_err"] / (tolerance * scale[0])
    if not volume_only:
        r = max(r, e["com_err"] / (tolerance * frame.diag),
                e["inertia_err"] / (tolerance * scale[4]))
    return float(r)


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
        # I = tr(C) E - C entry by entry: |dI_ii| <= sum_{j != i} dC_jj, |dI_ij| <= dC_ij
        dI = np.diag(np.trace(dC) - np.diag(dC)) + dC - np.diag(np.diag(dC))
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
    direction : (3,) float or None
        The unit direction of this solid's rays (:func:`choose_direction`); None for the
        total.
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
    direction: np.ndarray | None = None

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
            "direction": (None if self.direction is None
                          else [float(x) for x in self.direction]),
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
    direction : (3,) float or None
        The rays' unit direction when every solid has the same (each solid's own is its
        ``direction``), else None.
    config : KernelConfig
    warnings : list of str
    import_seconds : float
    repair_config : KernelConfig or None
        The deeper chip that re-cast the rays ``config`` left in doubt
        (:func:`repair_config`), None if there was none.
    file_unit : str or None
        The length unit a STEP file declares ('inch', 'metre', ...; its values are
        converted to ``unit`` on reading); None for arrays.
    """

    solids: list
    total: SolidProperties
    unit: str
    tolerance: float
    density: float
    seconds: float
    file: str | None = None
    direction: np.ndarray | None = field(default_factory=lambda: DIRECTION.copy())
    config: KernelConfig | None = None
    warnings: list = field(default_factory=list)
    import_seconds: float = 0.0
    repair_config: KernelConfig | None = None
    file_unit: str | None = None

    def as_dict(self) -> dict:
        return {"file": self.file, "unit": self.unit, "file_unit": self.file_unit,
                "tolerance": self.tolerance,
                "density": self.density, "seconds": self.seconds,
                "direction": (None if self.direction is None
                              else [float(x) for x in self.direction]),
                "solids": [s.as_dict() for s in self.solids], "total": self.total.as_dict(),
                "warnings": list(self.warnings)}


_TERMS = ("quadrature", "fixed_point", "result_size", "newton", "fit", "gaps",
          "inconsistent")


def _counted_terms(refine: bool):
    if refine:
        return ("quadrature", "newton", "fit", "gaps", "inconsistent")
    return ("quadrature", "fixed_point", "result_size", "fit", "gaps", "inconsistent")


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


def _face_fit_bounds(patches: PatchSet, face_errors, frame: RayFrame):
    """(k, 10) float: moment bounds from per-face distances: per face, area x distance x
    |y|^j, for each of the k columns of ``face_errors`` ((F, k) float, indexed by
    ``patches.face``; a patch of no face (-1), or of a face past its rows, counts 0): the
    fit error and the gap (edge or loop) the face is defined to.

    Area is the patches' (which cover the face's whole (u, v) box, so it bounds the
    trimmed face's); |a|, |b|, |t| are the largest over the face's control points.
    """
    cp = patches.control_points
    face_errors = np.asarray(face_errors, float).reshape(-1, np.shape(face_errors)[-1])
    k = face_errors.shape[1]
    if cp.shape[0] == 0:
        return np.zeros((k, 10))
    g, w = _gauss(4)
    P = cp.shape[0]
    # 4 x 4 Gauss rule on every patch's tensor grid
    _, Su, Sv = grid_derivatives(cp, g, g)
    area = (np.linalg.norm(np.cross(Su, Sv), axis=-1) * np.outer(w, w)).reshape(P, 16).sum(axis=1)
    face = np.asarray(patches.face, np.int64)
    err = np.zeros((P, k))
    # (a PatchSet given directly has face ids but no measured errors: exact, 0)
    on = (face >= 0) & (face < face_errors.shape[0])
    err[on] = face_errors[face[on]]
    loc = np.abs((cp.reshape(P, 16, 3) - frame.center) @ frame.axes.T)
    # (P, 3): max |a|, |b|, |t| about c (over a (P, 3, 16) copy: numpy reduces a middle
    # axis slowly)
    ext = np.ascontiguousarray(loc.transpose(0, 2, 1)).max(axis=2)
    ta = ext[:, 2]
    A, B = ext[:, 0], ext[:, 1]
    weights = np.column_stack([np.ones(P), A, B, ta, A * A, B * B, ta * ta, A * B, A * ta,
                               B * ta])                          # (P, 10)
    return (area[:, None] * err).T @ weights


# ---------------------------------------------------------------------------------------
# Sources


def _prepare(source, solid, tolerance):
    """(list of (name, spans source, PatchSet, per face (fit error, edge gap) (F, 2)),
    unit, file, warnings, import s, per part its fit tolerance relative to its own
    diagonal or None, the length unit the file declares or None).

    A path is imported with the fit tolerance that ``tolerance`` asks for
    (:func:`solidray.tolerances.fit_tolerance_rel`)."""
    from_path = isinstance(source, (str, os.PathLike))
    warnings = []
    file = None
    import_s = 0.0
    if from_path:
        from .cad_import import load_step
        t0 = time.perf_counter()
        # (only the solids asked for are fitted)
        source = load_step(source, relative_tolerance=tolerances.fit_tolerance_rel(tolerance),
                           solid=solid)
        import_s = time.perf_counter() - t0
    if hasattr(source, "patches") and hasattr(source, "solids") and hasattr(source, "solid_model"):
        model = source
        file = getattr(model, "path", None)
        warnings += list(getattr(model, "warnings", []))
        names = [s.name for s in model.solids]
        idx = _model_selection(model, solid)
        if isinstance(solid, str) and len(idx) > 1:
            warnings.append(f"solid {solid!r} names {len(idx)} solids; all of them are "
                            f"computed (give an assembly path to take one: "
                            f"{', '.join(repr(getattr(model.solids[i], 'path', '')) for i in idx)})")
        # A name several solids share (the two bodies of one part, two instances of one
        # product) labels each by its assembly path instead, which is unique
        # (among every solid of the file, loaded or not)
        everyone = getattr(model, "all_solid_names", None) or names
        shared = {n for n, c in collections.Counter(everyone).items() if c > 1}
        out = []
        for i in idx:
            label = (getattr(model.solids[i], "path", "") or names[i]
                     if names[i] in shared else names[i])
            out.append(_part_of(model.solid_model(i), label))
        # each solid's fit tolerance relative to its own diagonal, as it was fitted
        fit_rel = [float(sm.tolerance) / float(sm.length_scale)
                   if hasattr(sm, "tolerance") and hasattr(sm, "length_scale") else None
                   for _, sm, _, _ in out]
        unit = getattr(model, "unit", "mm")
        return out, unit, file, warnings, import_s, fit_rel, getattr(model, "file_unit", None)
    if isinstance(source, PatchSet):
        ps = source
    else:
        ps = PatchSet.from_patches(check_patches(source))
    if len(ps) == 0:
        raise ValueError("no patches")
    ns = ps.n_solids
    names = [f"solid{i}" for i in range(ns)]
    from .cad_import import select_solids
    idx = select_solids(names, solid, names)
    out = []
    for i in idx:
        sub = ps.subset(ps.solid == i)
        sub = PatchSet(sub.control_points, np.zeros(len(sub), np.int64), sub.face, sub.sign,
                       sub.param_map)
        out.append((names[i], sub, sub, np.zeros((0, 2))))
    return out, "", file, warnings, import_s, [None] * len(out), None


def _part_of(sm, label):
    """A :func:`_prepare` part of one solid's model ``sm``: (label, model, patches, per
    face (fit error, gap) (F, 2))."""
    # (the gaps a face is defined to: its edges' distance from it, and the gaps between
    # its loops' consecutive edges)
    fe = np.array([(f.fit_error, max(getattr(f, "edge_gap", 0.0), getattr(f, "loop_gap", 0.0)))
                   for f in sm.faces], float).reshape(-1, 2)
    return label, sm, sm.patches, fe


def _refit_part(part, fit_rel, ratio):
    """``part`` (of :func:`_prepare`, fitted to ``fit_rel`` of its solid's diagonal, its
    fit term ``ratio`` times the tolerance) fitted again from the OCCT solid its import
    kept (:meth:`solidray.cad_import.Model.refit`: the file is not read again), so that the
    fit term takes about ``MASSPROPS_REFIT_TARGET`` of the tolerance (the term scales with
    the fit tolerance), with that relative fit tolerance and the new fit's warnings;
    (None, None, []) where the model keeps no OCCT solid, or the fit is as close as it goes
    (``FIT_TOLERANCE_MIN_REL``)."""
    label, sm, _, _ = part
    new = max(tolerances.FIT_TOLERANCE_MIN_REL,
              fit_rel * tolerances.MASSPROPS_REFIT_TARGET / ratio)
    if not new < fit_rel or not hasattr(sm, "occt_solid"):
        return None, None, []
    # (a one-solid model, already at this solid's own scale; its fit's warnings are all
    # about this solid)
    try:
        sm.occt_solid(0)
    except RuntimeError:        # no OCCT solid kept (a pickled model)
        return None, None, []
    again = sm.refit(0, new)
    return _part_of(again, label), new, list(again.warnings)


def _coarse_fit_note(fit_rel) -> str:
    """What to say of a solid fitted to ``fit_rel`` of its size (or None) when rays slip
    between its faces: a fit much coarser than solidray's own opens such gaps (a cap's
    trim band reaching past its fitted side); '' otherwise."""
    if not fit_rel or fit_rel <= 2.0 * tolerances.FIT_TOLERANCE_MAX_REL:
        return ""
    return (f"its faces were fitted coarsely ({fit_rel:.2g} of its size: import with "
            f"relative_tolerance <= {tolerances.FIT_TOLERANCE_MAX_REL:.2g})")


def _model_selection(model, wanted) -> list:
    """Indices into ``model.solids`` of the solids ``wanted`` names: all of them where the
    model was loaded with that selection (``load_step(..., solid=wanted)``)."""
    loaded = getattr(model, "selection", None)
    if wanted is None or (type(loaded) is type(wanted) and loaded == wanted):
        return list(range(len(model.solids)))
    from .cad_import import select_solids
    return select_solids([s.name for s in model.solids], wanted,
                         [getattr(s, "path", s.name) for s in model.solids])


def _check_positive(name, x):
    if isinstance(x, bool):
        raise ValueError(f"{name} must be a number, got {x!r}")
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None
    if not (math.isfinite(x) and x > 0.0):
        raise ValueError(f"{name} must be positive and finite, got {x!r}")
    return x


def _check_tolerance(x) -> float:
    """A relative tolerance within [MASSPROPS_TOLERANCE_MIN, 1)."""
    x = _check_positive("tolerance", x)
    lo = tolerances.MASSPROPS_TOLERANCE_MIN
    if not lo <= x < 1.0:
        raise ValueError(f"tolerance must be relative, from {lo:g} (what float64 sums of a "
                         f"million rays can certify) to below 1, got {x!r}")
    return x


def _check_density(x) -> float:
    """A density in float64's normal range (a subnormal one loses its digits)."""
    x = _check_positive("density", x)
    if x < np.finfo(float).tiny:
        raise ValueError(f"density {x!r} is below float64's normal range")
    return x


def _check_max_rays(x):
    if x is None:
        return None
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1:
        raise ValueError(f"max_rays must be a positive integer, got {x!r}")
    return int(x)


# ---------------------------------------------------------------------------------------
# The entry point


def mass_properties(source, tolerance=1e-6, density=1.0, *, volume_only=False, solid=None,
                    config: KernelConfig | None = None, refine=True, threads=None,
                    max_rays=None, progress=None, direction=None,
                    refit=None) -> MassProperties:
    """Mass properties of solids by adaptive ray casting.

    Parameters
    ----------
    source : str, os.PathLike, Model, PatchSet or (P, 4, 4, 3) float
        A STEP path (imported with :func:`solidray.cad_import.load_step` at the fit
        tolerance that ``tolerance`` asks for, :func:`solidray.tolerances.fit_tolerance_rel`:
        1e-8 of the diagonal at 1e-6); a model from it (its fit is what it was imported
        with); a PatchSet; or the control points of one closed, outward-oriented,
        untrimmed patch solid.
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
    direction : (3,) float, optional
        The rays' direction for every solid (need not be unit length).  Default: per solid,
        :func:`choose_direction` (DIRECTION unless the solid has faces along it or shows
        it much of its surface edge-on).
    refit : bool, optional
        Fit a solid again, more closely, where the fit term alone would take more than
        ``MASSPROPS_REFIT_SHARE`` of the tolerance (a thin wall: its area is large for its
        volume), from the OCCT solid its import kept (:func:`_refit_part`).  Default: for
        a STEP path, which this call imports, and not for a model, whose fit is the
        caller's.

    Returns
    -------
    MassProperties
    """
    tolerance = _check_tolerance(tolerance)
    if refit is None:
        refit = isinstance(source, (str, os.PathLike))
    direction = _check_direction(direction)
    density = _check_density(density)
    max_rays = _check_max_rays(max_rays)
    if progress is not None and not callable(progress):
        raise ValueError(f"progress must be callable, got {type(progress).__name__}")
    t_start = time.perf_counter()
    parts, unit, file, warnings, import_s, fit_rel, file_unit = _prepare(source, solid,
                                                                         tolerance)
    t_start = time.perf_counter()
    cfg = kernel_config(tolerance, refine=refine) if config is None else config
    # The chip's shallow default leaves the odd grazing ray inconsistent; those are cast
    # again at the full depth (an explicit config is used as given)
    rcfg = (repair_config(cfg) if config is None and refine else None)
    results = []
    all_m = []
    n_parts = len(parts)
    for k, part in enumerate(parts):
        name, src, ps, fit_of = part
        t0 = time.perf_counter()
        prog = None
        if progress is not None:
            def prog(rays, ratio, k=k, name=name):
                done = 0.0 if ratio <= 0 else min(1.0, max(0.0, 1.0 - math.log10(max(ratio, 1.0)) / 6.0))
                progress((k + done) / n_parts, f"{name}: {rays} rays, error/target {ratio:.3g}")
        share = tolerances.MASSPROPS_REFIT_SHARE if refit and fit_rel[k] else None
        spent = 0   # rays of a first pass given up for a refit
        try:
            try:
                frame, _, fixed, q = _solid_quadrature(
                    src, ps, fit_of, tolerance, cfg, rcfg, refine, threads,
                    volume_only=volume_only, max_rays=max_rays, progress=prog,
                    direction=direction, refit_share=share)
            except _FitTooCoarse as too:
                # Fit it again, closer (where it cannot be, as it is), within the budget
                spent = too.rays
                again, rel, notes = _refit_part(part, fit_rel[k], too.ratio)
                if again is not None:
                    name, src, ps, fit_of = again
                    parts[k] = again
                    fit_rel[k] = rel
                    # (its import's warnings about its fit give way to the new fit's)
                    mine = f"{getattr(src.solids[0], 'path', '')}:"
                    warnings[:] = [w for w in warnings if mine == ":" or not w.startswith(mine)]
                    warnings += notes
                left = (tolerances.MASSPROPS_MAX_RAYS if max_rays is None else max_rays) - spent
                frame, _, fixed, q = _solid_quadrature(
                    src, ps, fit_of, tolerance, cfg, rcfg, refine, threads,
                    volume_only=volume_only, max_rays=max(1, left), progress=prog,
                    direction=direction)
        except InconsistentSolidError as e:
            hint = _coarse_fit_note(fit_rel[k])
            raise InconsistentSolidError(
                f"solid {name!r}: {e}" + (f"; or {hint}" if hint else ""), e.inconsistent,
                e.rays, e.reasons) from None
        except EmptySolidError as e:
            raise EmptySolidError(f"solid {name!r}: {e}") from None
        errors = dict(q.errors)
        errors.update(fixed)
        if q.inconsistent > max(tolerances.MASSPROPS_INCONSISTENT_MIN,
                                tolerances.MASSPROPS_INCONSISTENT_SHARE * q.rays):
            hint = _coarse_fit_note(fit_rel[k])
            warnings.append(f"{name}: {q.inconsistent} of {q.rays} rays stayed inconsistent "
                            f"(charged in the error estimate's 'inconsistent' term): its "
                            f"faces leave gaps at their edges, or its shell is not closed"
                            + (f"; {hint}" if hint else ""))
        res = _solid_result(name, q.moments, errors, frame, density, refine, rays=q.rays + spent,
                            patches=len(ps), inconsistent_rays=q.inconsistent,
                            repaired_rays=q.repaired, seconds=time.perf_counter() - t0,
                            converged=q.converged, cells=q.cells, max_level=q.max_level,
                            direction=frame.axes[2].copy())
        ee = res.error_estimate
        imax = max(float(np.max(np.abs(res.principal_moments))), np.finfo(float).tiny)
        refs = {"volume": max(abs(res.volume), np.finfo(float).tiny),
                "center_of_mass": frame.diag, "inertia": imax}
        over = [k for k, ref in refs.items()
                if not (volume_only and k != "volume") and ee[k] > tolerance * ref]
        if not q.converged:
            budget = tolerances.MASSPROPS_MAX_RAYS if max_rays is None else max_rays
            ratio = {k: ee[k] / (tolerance * refs[k]) for k in over}
            warnings.append(_budget_warning(name, q.rays + spent, budget, ratio))
        if q.converged and over:
            msg = f"{name}: the error estimate of {', '.join(over)} exceeds the tolerance"
            share = max(ee["terms"]["fit"][k] / (tolerance * refs[k]) for k in over)
            gaps = max(ee["terms"]["gaps"][x] / (tolerance * refs[x]) for x in over)
            if gaps >= 0.5:
                msg += (f" (the CAD model's own gaps at its edges (faces off their edges, a "
                        f"loop's edges apart) alone are "
                        f"{gaps:.2g} of it: the solid is not defined more closely)")
            elif share >= 0.5 and fit_rel[k]:
                # the fit term scales with the fit tolerance: aim it at 0.1 of the budget
                msg += (f" (the fit term alone is {share:.2g} of it: import with "
                        f"relative_tolerance={fit_rel[k] * 0.1 / share:.2g}; this solid's "
                        f"is {fit_rel[k]:.2g})")
            warnings.append(msg)
        results.append(res)
        all_m.append((q.moments, errors, frame))
    if len(parts) > 1:
        warnings += _overlap_warnings(parts, results, tolerance, threads)
    total = _total(results, all_m, density, refine)
    seconds = time.perf_counter() - t_start
    total.seconds = seconds
    # (a density whose mass or inertia passes float64's range: no number to give)
    vals = [total.mass, *np.ravel(total.inertia), *np.ravel(total.center_of_mass)]
    if not all(math.isfinite(float(v)) for v in vals):
        raise ValueError(f"density {density:g} times the solid's moments passes float64's "
                         f"range (mass {total.mass:.3g})")
    if progress is not None:
        progress(1.0, "done")
    dirs = [r.direction for r in results]
    common = dirs[0].copy() if all(np.array_equal(x, dirs[0]) for x in dirs) else None
    return MassProperties(results, total, unit, tolerance, density, seconds, file,
                          common, cfg, warnings, import_s, rcfg, file_unit)


#: Rays per side of the grid that looks for overlapping solids, and the most pairs checked.
_OVERLAP_GRID = 24
_OVERLAP_PAIRS = 100


def _budget_warning(name, rays, budget, ratio) -> str:
    """The warning of a solid whose quadrature stopped at the ray budget; ``ratio`` maps
    each quantity whose estimate exceeds the tolerance to estimate / tolerance.  With none
    over it, what stopped short is the quadrature's own share of the tolerance (what the
    fit and gaps terms leave, less ``MASSPROPS_BUDGET_MARGIN``) or the cells that are split
    regardless, where structure could hide between the rays: the estimates are within the
    tolerance but the result is not certified."""
    head = f"{name}: the quadrature stopped at the ray budget ({rays} rays of max_rays {budget})"
    tail = "; raise max_rays (--max-rays) or the tolerance"
    if not ratio:
        return (head + " with its error estimates within the tolerance, but before its "
                "quadrature term met its share of the tolerance or every cell where "
                "structure could hide between the rays was split" + tail)
    by = ", ".join(f"{k.replace('_', ' ')} {r:.0f}x" if r >= 10 else
                   f"{k.replace('_', ' ')} {r:.2g}x" for k, r in ratio.items())
    return head + f" before its error estimate met the tolerance ({by} the tolerance)" + tail


def _overlap_warnings(parts, results, tolerance, threads) -> list:
    """Warnings for solids that overlap (the total counts their common volume twice).

    For each pair of ``parts`` (:func:`_prepare`) whose control-point boxes overlap, a
    ``_OVERLAP_GRID``-squared grid of rays through the common box is cast through both,
    and the spans' common length integrated over it; a pair is reported where that
    exceeds ``tolerance`` of the smaller solid's volume (``results``).  Solids that only
    touch share no length.  A coarse grid can miss a thin interference: this flags
    overlaps, it does not prove their absence.
    """
    from .grouping import spans
    boxes = [(ps.boxes[1][0], ps.boxes[2][0]) for _, _, ps, _ in parts]
    pairs = [(i, j) for i in range(len(parts)) for j in range(i + 1, len(parts))
             if np.all(np.minimum(boxes[i][1], boxes[j][1])
                       > np.maximum(boxes[i][0], boxes[j][0]))]
    out = []
    cfg = kernel_config(tolerance)
    n = _OVERLAP_GRID
    g = (np.arange(n) + 0.5) / n
    for i, j in pairs[:_OVERLAP_PAIRS]:
        lo = np.maximum(boxes[i][0], boxes[j][0])
        hi = np.minimum(boxes[i][1], boxes[j][1])
        corners = np.array([[(lo, hi)[k >> c & 1][c] for c in range(3)] for k in range(8)])
        fr = ray_frame(corners)
        a = np.repeat(fr.lo[0] + g * (fr.hi[0] - fr.lo[0]), n)
        b = np.tile(fr.lo[1] + g * (fr.hi[1] - fr.lo[1]), n)
        o = fr.origins(a, b)
        d = np.broadcast_to(fr.axes[2], o.shape)
        si, sj = (spans(parts[k][1], o, d, cfg, threads=threads, origins_outside=True)
                  for k in (i, j))
        common = 0.0
        for r in np.intersect1d(si.ray, sj.ray):
            for x0, x1 in zip(si.t_enter[si.ray == r], si.t_exit[si.ray == r]):
                y0 = sj.t_enter[sj.ray == r]
                y1 = sj.t_exit[sj.ray == r]
                common += float(np.clip(np.minimum(x1, y1) - np.maximum(x0, y0), 0.0,
                                        None).sum())
        vol = common * (fr.hi[0] - fr.lo[0]) * (fr.hi[1] - fr.lo[1]) / (n * n)
        small = min(abs(results[i].volume), abs(results[j].volume))
        if vol > tolerance * small:
            out.append(f"solids {parts[i][0]!r} and {parts[j][0]!r} overlap (about "
                       f"{vol:.3g} of the smaller's {small:.3g}, from a {n}x{n} ray grid): "
                       f"the total counts that volume twice")
    if len(pairs) > _OVERLAP_PAIRS:
        out.append(f"checked {_OVERLAP_PAIRS} of the {len(pairs)} pairs of solids whose "
                   f"boxes overlap for overlapping volume")
    return out


def _check_scale(ps: PatchSet) -> None:
    """Refuse a solid whose moments would leave float64's normal range
    (``tolerances.MASSPROPS_LENGTH_MIN``, ``MASSPROPS_LENGTH_MAX``)."""
    size, big = ps.length_scale, ps.coordinate_range[0]
    lo, hi = tolerances.MASSPROPS_LENGTH_MIN, tolerances.MASSPROPS_LENGTH_MAX
    if not lo <= size <= hi:
        raise ValueError(f"the solid is {size:.3g} across: its moments (up to the fifth "
                         f"power of its size) need a size in [{lo:.3g}, {hi:.3g}] "
                         f"(2**-96 .. 2**96); scale the model")
    if big > hi:
        raise ValueError(f"a coordinate is {big:.3g}: the parallel-axis moments need "
                         f"coordinates up to {hi:.3g} (2**96); move or scale the model")


def _planar_faces(source):
    """(F,) bool: which of ``source.faces`` (a Model's) are planes; None without faces."""
    faces = getattr(source, "faces", None)
    if not faces:
        return None
    return np.array([f.surface_type == "plane" for f in faces], bool)


def _smooth_edges(cp):
    """Pairs of patches that share a boundary curve (the same four control points, in
    either order, bit for bit) along which their normals agree: (k, 2) int.

    The normals are compared at 1/4, 1/2 and 3/4 of the curve; they agree where every
    angle is under ``tolerances.RAW_FACE_SMOOTH_ANGLE``.  A curve collapsed to a point (a
    pole) joins nothing."""
    P = cp.shape[0]
    # The four boundary curves of each patch: u = 0, u = 1, v = 0, v = 1
    curves = np.stack([cp[:, 0], cp[:, 3], cp[:, :, 0], cp[:, :, 3]], axis=1).reshape(
        P * 4, 4, 3)
    flat = curves.reshape(P * 4, 12)
    rev = curves[:, ::-1].reshape(P * 4, 12)
    # Each curve as the lexicographically smaller of itself and its reverse
    use_rev = np.zeros(P * 4, bool)
    tied = np.ones(P * 4, bool)
    for c in range(12):
        use_rev |= tied & (rev[:, c] < flat[:, c])
        tied &= rev[:, c] == flat[:, c]
    canon = np.where(use_rev[:, None], rev, flat)
    point = (curves == curves[:, :1]).all(axis=(1, 2))
    _, inv, cnt = np.unique(canon, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    # Unit normals at three points along each curve, in the canonical order
    s = np.array([0.25, 0.5, 0.75])
    ends = np.array([0.0, 1.0])
    _, su, sv = grid_derivatives(cp, ends, s)                    # (P, 2, 3, 3): u edges
    _, tu, tv = grid_derivatives(cp, s, ends)                    # (P, 3, 2, 3): v edges
    n = np.concatenate([np.cross(su, sv), np.cross(tu, tv).transpose(0, 2, 1, 3)],
                       axis=1).reshape(P * 4, 3, 3)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), np.finfo(float).tiny)
    n[use_rev] = n[use_rev][:, ::-1]
    order = np.argsort(inv, kind="stable")
    key = inv[order]
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    pairs = first[cnt[key[first]] == 2]
    e1, e2 = order[pairs], order[pairs + 1]
    keep = ~point[e1]
    e1, e2 = e1[keep], e2[keep]
    cos = np.clip((n[e1] * n[e2]).sum(axis=-1), -1.0, 1.0)
    smooth = (np.arccos(cos) < tolerances.RAW_FACE_SMOOTH_ANGLE).all(axis=1)
    return np.column_stack([e1[smooth] // 4, e2[smooth] // 4])


def _own_faces(ps: PatchSet) -> PatchSet:
    """``ps`` with its untrimmed patches (face -1) gathered into faces: the patches joined
    by smooth shared boundaries (:func:`_smooth_edges`), each such set numbered as a face,
    after the real ones.

    The quadrature tells structure by the faces a cell's rays cross (its signatures and
    face sequences, the footprints of faces none of its rays crosses): with every patch of
    a raw patch set under one face -1 it saw none across a cube's edges, and the raw unit
    cube came out 8.4e-6 off at tolerance 1e-6, on an estimate of 1.9e-7 (a helper's
    fuzzing, session 20); each patch a face of its own made every patch boundary of a
    smooth surface structure (the raw 8448-patch NURBS sphere: 1M rays at 1e-4, not
    converged, where one face needs 65k)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    face = np.asarray(ps.face, np.int64)
    own = np.flatnonzero(face < 0)
    if own.size == 0:
        return ps
    # The sets: connected components of the graph of smooth edges, numbered in the order
    # of their first patch
    e = _smooth_edges(np.asarray(ps.control_points, float)[own])
    n = own.size
    _, ids = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])),
                                             shape=(n, n)), directed=False)
    key = face.copy()
    key[own] = (face.max() + 1) + ids
    return PatchSet(ps.control_points, ps.solid, key, ps.sign, ps.param_map)


def _solid_quadrature(src, ps, fit_of, tolerance, cfg, rcfg, refine, threads, *,
                      volume_only=False, max_rays=None, progress=None, direction=None,
                      refit_share=None):
    """One solid's ray frame, caster, terms known before casting ({"fit", "gaps"}: (10,)
    each) and :class:`QuadratureResult`, as :func:`mass_properties` computes them
    (``src, ps, fit_of`` a part of :func:`_prepare`, ``fit_of`` its (F, 2) per-face fit
    errors and edge gaps; ``cfg, rcfg`` the chip's and the repair casts' configurations;
    ``direction`` the rays', default :func:`choose_direction`'s; ``refit_share``: raise
    :class:`_FitTooCoarse` where the fit term takes more of the tolerance)."""
    _check_scale(ps)
    if direction is None:
        direction = choose_direction(ps.control_points, ps.face)
    frame = ray_frame(ps.control_points, direction)
    keyed = _own_faces(ps)
    one = _Solid1(src, keyed, frame, build_bvh(ps.control_points, direction=frame.axes[2]))
    cast = _make_caster(one, cfg, refine, threads, rcfg)
    # The fit's error and the CAD model's own gaps at its edges: area x distance per face
    fit, gaps = _face_fit_bounds(ps, fit_of, frame)
    fixed = {"fit": fit, "gaps": gaps}
    q = integrate_rays(cast, frame, tolerance, volume_only=volume_only, max_rays=max_rays,
                       progress=progress, fixed_errors=fixed["fit"] + fixed["gaps"],
                       probes=edge_probes(src, ps, frame, tolerance),
                       footprints=footprints(src, keyed, frame), face_planar=_planar_faces(src),
                       threads=_n_threads(threads),
                       refit=None if refit_share is None else (fit, refit_share))
    return frame, cast, fixed, q


def _quadrature(source, tolerance, *, max_rays=None, threads=None, direction=None):
    """``(frame, cast, QuadratureResult)`` of the first solid of ``source`` at
    ``tolerance`` with the defaults of :func:`mass_properties` (its chip configuration,
    Newton, repair casts): for looking inside its quadtree (``bench/massprops.py``, tests)."""
    _, src, ps, fit_of = _prepare(source, None, tolerance)[0][0]
    cfg = kernel_config(tolerance)
    frame, cast, _, q = _solid_quadrature(src, ps, fit_of, tolerance, cfg, repair_config(cfg),
                                          True, threads, max_rays=max_rays,
                                          direction=_check_direction(direction))
    return frame, cast, q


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


def _direction_arg(text):
    import argparse
    try:
        return _check_direction([float(x) for x in text.split(",")])
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{e} (as X,Y,Z)") from None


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
    parser.add_argument("--direction", type=_direction_arg, default=None, metavar="X,Y,Z",
                        help="the rays' direction for every solid (default: per solid, "
                             "a generic one that sees little of its surface edge-on); "
                             "with a negative first component write it with '=': "
                             "--direction=-0.3,0.9,0.3")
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
    # the total's spread: the largest of its solids' (each relative to its own solid): an
    # indication of how far OCCT's integrators disagree, not a bound on the total's
    total = {"volume": V, "center_of_mass": com, "inertia": I,
             "spread": {k: max(o["spread"][k] for o in out) for k in out[0]["spread"]}}
    res = []
    for o in out + [total]:
        res.append({"volume": o["volume"], "mass": density * o["volume"],
                    "center_of_mass": np.asarray(o["center_of_mass"]),
                    "inertia": density * np.asarray(o["inertia"]),
                    "principal_moments": np.linalg.eigvalsh(density * np.asarray(o["inertia"])),
                    "spread": dict(o["spread"])})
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
            "principal_moments": [float(x) for x in r["principal_moments"]],
            "spread": {k: float(v) for k, v in r["spread"].items()}}


def run(args) -> int:
    import json
    from .cad_import import load_step
    tol = _check_tolerance(args.tolerance)
    rho = _check_density(args.density)
    t0 = time.perf_counter()
    model = load_step(args.file, relative_tolerance=tolerances.fit_tolerance_rel(tol),
                      solid=args.solid)
    t_import = time.perf_counter() - t0
    bar = _Progress()
    try:
        max_rays = getattr(args, "max_rays", None)
        if max_rays is not None and max_rays < 1:
            raise ValueError(f"--max-rays must be a positive integer, got {max_rays}")
        # (numpy's overflow warnings are not this program's output: an overflow is
        # refused in one line)
        with np.errstate(over="ignore", invalid="ignore"):
            mp = mass_properties(model, tol, rho, volume_only=args.volume_only,
                                 solid=args.solid, threads=getattr(args, "threads", None),
                                 max_rays=max_rays, progress=bar,
                                 direction=getattr(args, "direction", None),
                                 refit=True)   # (this command imported it, at the default fit)
    finally:
        bar.close()
    mp.import_seconds = t_import
    diag = model.length_scale
    ref = None
    if args.compare:
        names = [s.name for s in model.solids]
        sel = _model_selection(model, args.solid)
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
             ("rays along " + (_fmt3(mp.direction) if mp.direction is not None
                               else "each solid's own direction")
              + f"; chip L={mp.config.bits}, D={mp.config.max_depth}")
             + (f" (D={mp.repair_config.max_depth} for rays in doubt)" if mp.repair_config else "")
             + "; "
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
                     f"(repaired {p.repaired_rays}), quadtree cells {p.cells}"
                     + (f", along {_fmt3(p.direction)}" if mp.direction is None
                        and p.direction is not None else ""))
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
            sp = r["spread"]
            if any(sp[k] > tolerances.REFERENCE_SPREAD_SHOWN for k in sp):
                lines.append(f"  OCCT's own spread volume {sp['volume']:.2e}, centre "
                             f"{sp['center_of_mass']:.2e}, inertia {sp['inertia']:.2e} "
                             f"(its adaptive and plain integrators differ by this much: "
                             f"the reference is not known better)")
    lines.append("")
    lines.append("(* = reported for information, not counted: Newton replaces the chip's t)")
    tail = f"time: import {t_import:.2f} s, solidray {mp.seconds:.2f} s"
    if ref_s is not None:
        tail += f", OCCT BRepGProp {ref_s:.3f} s"
    lines.append(tail)
    lines += [f"warning: {w}" for w in mp.warnings]
    return "\n".join(lines)
