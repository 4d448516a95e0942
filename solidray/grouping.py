"""From the chip's result subpatches to crossings, and from crossings to entry/exit spans.

One crossing of a surface shows up as several result subpatches: neighbours in (u, v),
results on both patches at a patch edge, on both faces at a face edge, on all faces at a
vertex.  A ray tangent to the surface, or lying in a planar face, gives a run of results
whose normals are perpendicular to it.  The steps (each a small function below):

1. **Intersections within a patch**: results of one ray and one patch whose parameter
   boxes touch or overlap and whose t-intervals overlap are one intersection, summarized
   by its averages and its bounding t-interval; optionally its (u, v, t) is polished by
   Newton on the patch (``refine``), which the chip's box never is.
2. **Trimming**: an intersection on a trimmed face counts only where the face's boundary
   loops say its (u, v) is inside (``source.face_contains``).
3. **Crossings**: intersections of one ray and one solid whose t-intervals overlap are one
   crossing (a patch edge, a face edge, a vertex, a tangency, a ray lying in a face).
4. **Classification**: a crossing is an entry (+1), an exit (-1) or a touch (0).  Along the
   ray, its first and its last result that is not grazing tell which side the ray comes
   from and goes to: ``(side_first + side_last) / 2`` with side = -sign(n . d) from the
   exact outward normal at the result's centre.  A plain crossing has both the same; a
   tangency or a ray in a face enters and leaves on the same side, net zero.
5. **Winding**: per ray and solid, the count after the last crossing is 0 (outside), so the
   count at the origin is minus the sum of the nets; it must stay 0 or 1 throughout, and
   be 0 at an origin outside the solid's box.  Spans are where it is 1.  A ray that breaks
   this is *inconsistent*: it is re-cast from a nudged origin (``repair``) and reported,
   never integrated silently.  Given a deeper ``repair_config``, the inconsistent rays
   and those whose crossings a shallow chip may have merged (a touch, a *folded*
   crossing, an unpolished one) are first cast again with it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from . import tolerances
from .allhits import Hits, _max_abs, all_hits, build_bvh, check_rays
from .bezier import eval_patch_at, patch_derivatives
from .kernel import KernelConfig
from .kernel._chip import JIT
from .patchset import PatchSet

__all__ = ["Spans", "Crossings", "spans", "crossings_from_hits", "patch_derivatives"]

# Compiled kernels take numpy's division semantics (inf / NaN, no ZeroDivisionError)
_JIT = dict(JIT, error_model="numpy")

#: Reasons a ray is inconsistent, by code.
REASONS = ("count goes negative", "count exceeds one", "count does not return to zero",
           "origin outside the solid's box but count starts inside")


@njit(**_JIT)
def _every_row_kernel(index, n):
    if index.shape[0] != n:
        return False
    for k in range(n):
        if index[k] != k:
            return False
    return True


def _every_row(index, n) -> bool:
    """Whether ``index`` (a bool mask or an int array) selects rows 0 .. n-1 in order."""
    if index.ndim != 1:
        return False
    if index.dtype == np.bool_:
        return index.shape[0] == n and bool(index.all())
    if not np.issubdtype(index.dtype, np.integer):
        return False
    return _every_row_kernel(np.ascontiguousarray(index, dtype=np.int64), n)


@dataclass(frozen=True)
class Crossings:
    """Where rays cross solids' surfaces, one row per crossing.

    Attributes
    ----------
    ray, solid, patch : (n,) int
        ``patch`` is the first patch (in t) that makes up the crossing.
    t : (n,) float
        Crossing distance along the unit direction.
    t_lo, t_hi : (n,) float
        Bounding t-interval of its results.
    kind : (n,) int
        +1 entry, -1 exit, 0 touch.
    u, v : (n,) float
        Parameters on ``patch``.
    normal : (n, 3) float
        Outward unit normal there.
    folded : (n,) bool
        Its results' normals (the chip's, oriented) face both ways along the ray: the
        crossing's boxes hold a silhouette, a tangency, or crossings that the chip did not
        separate at its depth.
    polished : (n,) bool
        Newton (``refine``) converged on every intersection that makes it up, so ``t`` is
        the float64 root; elsewhere ``t`` is the chip's average, or, for an entry or exit
        where the ray runs along the surface (some of its results grazing: it lies in a
        face for a stretch), the end of that run on the solid's inside (the interior's
        span, as a ray lying in a face from outside is a touch): for an entry ``t_hi``,
        or the last Newton root in it if that lies within a result box of ``t_hi`` (where
        the run meets a face across the ray, at an edge); for an exit ``t_lo`` or the
        first root.
    """

    ray: np.ndarray
    solid: np.ndarray
    patch: np.ndarray
    t: np.ndarray
    t_lo: np.ndarray
    t_hi: np.ndarray
    kind: np.ndarray
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    folded: np.ndarray
    polished: np.ndarray

    def __len__(self):
        return self.ray.shape[0]

    def take(self, index, rays=None) -> "Crossings":
        """The rows ``index`` (a mask or indices); ``rays`` maps their ray numbers.  Every
        row in order (an all-true mask, ``arange(n)``: what a cast without a drop or a
        re-sort asks for) is this object itself, uncopied."""
        index = np.asarray(index)
        if rays is None and _every_row(index, len(self)):
            return self
        out = {f: getattr(self, f)[index] for f in self.__dataclass_fields__}
        if rays is not None:
            out["ray"] = rays[out["ray"]]
        return Crossings(**out)

    @staticmethod
    def concatenate(parts) -> "Crossings":
        return Crossings(**{f: np.concatenate([getattr(c, f) for c in parts])
                            for f in Crossings.__dataclass_fields__})


@dataclass(frozen=True)
class Spans:
    """Inside spans of rays through solids.

    Attributes
    ----------
    ray, solid : (m,) int
    t_enter, t_exit : (m,) float
        World distance along the unit direction from the ray's (possibly nudged) origin.
    inconsistent : (k,) int
        Rays that could not be resolved even after repair; none of their spans is given.
    inconsistent_solid : (k,) int
        The solid whose crossings broke the count (a ray can appear once per solid).
    reason : (k,) object
        Why, in words.
    repaired : int
        Rays that were inconsistent and became consistent when re-cast.
    detected : int
        Rays found inconsistent in the first cast (repaired ones included).
    deepened : int
        Consistent rays re-cast with ``repair_config`` because a crossing was a touch,
        folded or not polished (:class:`Crossings`); one that no re-cast resolves keeps
        its first cast.
    nudge : (R, 3) float
        Offset added to each ray's origin by the repair (zero for most rays).
    crossings : Crossings
        Of the consistent casts.
    n_rays, n_solids : int
    hits : int
        Result subpatches the chip reported in the first cast.
    reduced : int
        Ray/patch pairs searched again shallower because of too many results.
    """

    ray: np.ndarray
    solid: np.ndarray
    t_enter: np.ndarray
    t_exit: np.ndarray
    inconsistent: np.ndarray
    inconsistent_solid: np.ndarray
    reason: np.ndarray
    repaired: int
    detected: int
    deepened: int
    nudge: np.ndarray
    crossings: Crossings
    n_rays: int
    n_solids: int
    hits: int
    reduced: int

    def __len__(self):
        return self.ray.shape[0]

    @property
    def length(self) -> np.ndarray:
        """(m,) float: span lengths."""
        return self.t_exit - self.t_enter


# ---------------------------------------------------------------------------------------
# Compiled helpers: numpy's semantics, operation for operation
#
# The kernels below reproduce, bit for bit, what the vectorized numpy formulation of the
# same steps computes (np.minimum/maximum/clip on ties and NaN, the summation order of
# np.linalg.norm and np.einsum over rows of 3, LAPACK's 3x3 LU solve, numpy's sort order
# with NaN last), so that the crossings do not depend on how the work is laid out.


@intrinsic
def _fma(typingctx, a, b, c):
    # a * b + c with one rounding (llvm.fma: exact on every target, in hardware or not)
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        f64 = ir.DoubleType()
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(f64, [f64] * 3),
                                            "llvm.fma.f64")
        return builder.call(fn, args)

    return sig, codegen


@njit(**_JIT)
def _minimum(a, b):
    # np.minimum: NaN wins, a tie gives the second argument
    if a < b or a != a:
        return a
    return b


@njit(**_JIT)
def _maximum(a, b):
    # np.maximum: NaN wins, a tie gives the second argument
    if a > b or a != a:
        return a
    return b


@njit(**_JIT)
def _same(a, b):
    # a and b are the same float bit for bit (NaN never is)
    return a == b and np.copysign(1.0, a) == np.copysign(1.0, b)


@njit(**_JIT)
def _clip(x, lo, hi):
    # np.clip
    return _minimum(_maximum(x, lo), hi)


@njit(**_JIT, inline="always")
def residual_floor(roundoff, mag, ox, oy, oz, t):
    """What float64 leaves in a Newton residual |S(u, v) - o - t d| by itself:
    ``roundoff`` (tolerances.NEWTON_ROUNDOFF) times ``mag + |o|_inf + |t|``, ``mag`` the
    patch's largest |control-point coordinate|.  The one test of convergence, for
    :func:`_polish` and the mass properties' ``newton`` term alike."""
    return roundoff * (mag + max(abs(ox), abs(oy), abs(oz)) + abs(t))


@njit(**_JIT)
def _norm3(x0, x1, x2):
    # np.linalg.norm of a row of 3
    return np.sqrt((x0 * x0 + x1 * x1) + x2 * x2)


@njit(**_JIT)
def _dot3(a0, a1, a2, b0, b1, b2):
    # np.einsum("ij,ij->i") of a row of 3 (its SIMD kernel pairs lanes 0 and 2)
    return (a0 * b0 + a2 * b2) + a1 * b1


@njit(**_JIT, inline="always")
def _lu_solve3(a00, a01, a02, a10, a11, a12, a20, a21, a22, f0, f1, f2):
    """Solve ``A x = f`` for one 3x3 system: Gaussian elimination with partial pivoting.

    Parameters
    ----------
    a00 ... a22 : float
        ``A`` by rows.
    f0, f1, f2 : float

    Returns
    -------
    ok : bool
        Whether every pivot is non-zero and their product, taken as
        ``exp(sum log |u_ii|)`` where the plain product would leave the float range, is
        finite and non-zero; x is only solved then.
    x0, x1, x2 : float

    Notes
    -----
    The operation order is LAPACK's as OpenBLAS 0.3.2x ran it (getf2 left-looking, the
    column below the pivot scaled by the pivot's reciprocal, getrs by axpy, fused
    multiply-adds), so on those builds it matched np.linalg.solve bit for bit.  It is
    the project's own solve: its bits do not depend on the numpy installed (OpenBLAS
    0.3.31 rounds differently).  Partial pivoting on 3x3 is backward stable, with growth
    at most 4; ``tests/test_grouping.py`` holds its residuals to that bound.
    """
    # getf2, column 0: pivot (the first largest), row swap, scale by the reciprocal
    p0 = 0
    big = abs(a00)
    if abs(a10) > big:
        p0 = 1
        big = abs(a10)
    if abs(a20) > big:
        p0 = 2
    if p0 == 1:
        a00, a01, a02, f0, a10, a11, a12, f1 = a10, a11, a12, f1, a00, a01, a02, f0
    elif p0 == 2:
        a00, a01, a02, f0, a20, a21, a22, f2 = a20, a21, a22, f2, a00, a01, a02, f0
    if a00 == 0.0:
        return False, 0.0, 0.0, 0.0
    r = 1.0 / a00
    l10 = a10 * r
    l20 = a20 * r
    # column 1: gemv update, pivot, scale
    b1 = a11 - l10 * a01
    b2 = a21 - l20 * a01
    if abs(b2) > abs(b1):
        l10, b1, a12, f1, l20, b2, a22, f2 = l20, b2, a22, f2, l10, b1, a12, f1
    if b1 == 0.0:
        return False, 0.0, 0.0, 0.0
    l21 = b2 * (1.0 / b1)
    # column 2: dot update of row 1, gemv update of row 2
    u12 = a12 - l10 * a02
    u22 = a22 - _fma(l21, u12, l20 * a02)
    if u22 == 0.0:
        return False, 0.0, 0.0, 0.0
    # The determinant is finite and non-zero whenever the plain product of the pivots is
    # far inside the float range (always, but for extreme scales: then it is taken in logs)
    prod = abs(a00) * abs(b1) * abs(u22)
    if not (1e-300 <= prod <= 1e300):
        det = np.exp((np.log(abs(a00)) + np.log(abs(b1))) + np.log(abs(u22)))
        if not np.isfinite(det) or det == 0.0:
            return False, 0.0, 0.0, 0.0
    # getrs (rows already swapped): unit lower, then upper triangular solve by axpy
    y1 = _fma(-f0, l10, f1)
    y2 = _fma(-f0, l20, f2)
    y2 = _fma(-y1, l21, y2)
    x2 = y2 / u22
    y1 = _fma(-x2, u12, y1)
    y0 = _fma(-x2, a02, f0)
    x1 = y1 / b1
    y0 = _fma(-x1, a01, y0)
    return True, y0 / a00, x1, x2


@njit(**_JIT)
def _before(ka, fa, kb, fb):
    # (ka, fa) sorts strictly before (kb, fb): lexicographic, NaN last as numpy sorts
    if ka != kb:
        return ka < kb
    return fa < fb or (fb != fb and fa == fa)


@njit(**_JIT)
def _sort_run(idx, lo, hi, key, val, tmp):
    # Stable sort of idx[lo:hi] by (key[idx], val[idx]): insertion for short runs, merging
    # for long ones (a ray grazing a face has thousands of results)
    if hi - lo <= 32:
        for a in range(lo + 1, hi):
            x = idx[a]
            b = a - 1
            while b >= lo and _before(key[x], val[x], key[idx[b]], val[idx[b]]):
                idx[b + 1] = idx[b]
                b -= 1
            idx[b + 1] = x
        return
    mid = (lo + hi) // 2
    _sort_run(idx, lo, mid, key, val, tmp)
    _sort_run(idx, mid, hi, key, val, tmp)
    i, j, k = lo, mid, lo
    while i < mid and j < hi:
        if _before(key[idx[j]], val[idx[j]], key[idx[i]], val[idx[i]]):
            tmp[k] = idx[j]
            j += 1
        else:
            tmp[k] = idx[i]
            i += 1
        k += 1
    while i < mid:
        tmp[k] = idx[i]
        i += 1
        k += 1
    while j < hi:
        tmp[k] = idx[j]
        j += 1
        k += 1
    idx[lo:hi] = tmp[lo:hi]


@njit(**_JIT)
def _order_by_ray(idx, ray, key, val):
    # Sort idx (already in ray order) by (ray, key, val) stably, one ray's run at a time
    tmp = np.empty_like(idx)
    n = idx.shape[0]
    a = 0
    while a < n:
        b = a + 1
        while b < n and ray[idx[b]] == ray[idx[a]]:
            b += 1
        _sort_run(idx, a, b, key, val, tmp)
        a = b
    return idx


@njit(**_JIT)
def _is_sorted(ray, solid, t):
    # Rows already in np.lexsort((t, solid, ray)) order (so that sort is the identity)
    for k in range(1, ray.shape[0]):
        if ray[k] != ray[k - 1]:
            if ray[k] < ray[k - 1]:
                return False
        elif _before(solid[k], t[k], solid[k - 1], t[k - 1]):
            return False
    return True


@njit(**_JIT)
def _nondecreasing(x):
    for k in range(1, x.shape[0]):
        if x[k] < x[k - 1]:
            return False
    return True


def _lexsort3(ray, solid, t):
    """np.lexsort((t, solid, ray)), skipping the sort when the rows are in order already;
    otherwise a stable sort by ray (the rows are a few ray-ordered runs: a cast and its
    re-casts), then each ray's run sorted alone by (solid, t), stably: the same
    permutation, without a three-key sort of every row."""
    if _is_sorted(ray, solid, t):
        return np.arange(ray.shape[0])
    ray = np.ascontiguousarray(ray)
    idx = (np.arange(ray.shape[0]) if _nondecreasing(ray)
           else np.argsort(ray, kind="stable"))
    return _order_by_ray(idx, ray, np.ascontiguousarray(solid), np.ascontiguousarray(t))


@njit(**_JIT, inline="always")
def _outward_normal(cp, p, sign, x, y, f0, f1, f2, degenerate_rel):
    # Unit outward normal sign (Su x Sv) at (x, y) of patch p; the fallback (f0, f1, f2)
    # where Su x Sv vanishes (poles)
    _, _, _, ux, uy, uz, vx, vy, vz = eval_patch_at(cp, p, x, y)
    n0 = uy * vz - uz * vy
    n1 = uz * vx - ux * vz
    n2 = ux * vy - uy * vx
    nn = _norm3(n0, n1, n2)
    if nn > degenerate_rel * (_norm3(ux, uy, uz) * _norm3(vx, vy, vz)):
        return n0 / nn * sign, n1 / nn * sign, n2 / nn * sign
    return f0 * sign, f1 * sign, f2 * sign


@njit(**_JIT, inline="always")
def _result_cos(cp, sign, ray, patch, u0, u1, v0, v1, normal, d, i, degenerate_rel):
    """``n . d`` of result i: its exact unit outward normal at its parameter box's centre
    (:func:`_outward_normal`, the chip's ``normal`` where that vanishes) and its ray's
    direction."""
    p = patch[i]
    r = ray[i]
    n0, n1, n2 = _outward_normal(cp, p, sign[p], 0.5 * (u0[i] + u1[i]), 0.5 * (v0[i] + v1[i]),
                                 normal[i, 0], normal[i, 1], normal[i, 2], degenerate_rel)
    return _dot3(n0, n1, n2, d[r, 0], d[r, 1], d[r, 2])


@njit(**_JIT)
def _outward_normals(cp, index, sign, u, v, fallback, degenerate_rel):
    """Unit outward normals ``sign (Su x Sv)``; ``fallback`` where that vanishes.

    Parameters
    ----------
    cp : (P, 4, 4, 3) float
    index : (n,) int
        Patch of each query.
    sign : (n,) float
        Orientation (+1 / -1) of each query's patch.
    u, v : (n,) float
    fallback : (n, 3) float
        Normals for degenerate points (sphere poles, cone apices).
    degenerate_rel : float
        ``|Su x Sv|`` at most this fraction of ``|Su| |Sv|`` is degenerate.

    Returns
    -------
    (n, 3) float
    """
    n = u.shape[0]
    out = np.empty((n, 3))
    for k in range(n):
        out[k, 0], out[k, 1], out[k, 2] = _outward_normal(
            cp, index[k], sign[k], u[k], v[k], fallback[k, 0], fallback[k, 1],
            fallback[k, 2], degenerate_rel)
    return out


# ---------------------------------------------------------------------------------------
# Step 1: intersections within a patch


@njit(**_JIT)
def _hit_order(ray, patch, t_in):
    """np.lexsort((t_in, patch, ray)) of the results.

    all_hits gives them in ray order; each ray's run is then sorted on its own.

    Parameters
    ----------
    ray, patch : (n,) int
    t_in : (n,) float

    Returns
    -------
    (n,) int
    """
    n = ray.shape[0]
    in_ray_order = True
    for i in range(1, n):
        if ray[i] < ray[i - 1]:
            in_ray_order = False
            break
    idx = np.arange(n) if in_ray_order else np.argsort(ray, kind="mergesort")
    return _order_by_ray(idx, ray, patch, t_in)


@njit(**_JIT, inline="always")
def _root(parent, x):
    # Union-find root, halving the path
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(**_JIT)
def _cluster(ray, patch, u0, u1, v0, v1, t_in, t_out):
    """Connected components of overlapping results of one (ray, patch).

    Parameters
    ----------
    ray, patch : (n,) int
    u0, u1, v0, v1, t_in, t_out : (n,) float
        The results in (ray, patch, t_in) order.

    Returns
    -------
    (n,) int
        Per result, the first result of its component: two results are connected when
        their parameter boxes touch or overlap and their t-intervals overlap.
    """
    n = ray.shape[0]
    parent = np.arange(n)
    start = 0
    while start < n:
        end = start + 1
        while end < n and ray[end] == ray[start] and patch[end] == patch[start]:
            end += 1
        # Sweep in t_in order: later results starting after a's t_out cannot meet a
        for a in range(start, end):
            for b in range(a + 1, end):
                if t_in[b] > t_out[a]:
                    break
                # all five tests at once (no branch per test: they are unpredictable)
                if ((u0[b] <= u1[a]) & (u0[a] <= u1[b]) & (v0[b] <= v1[a])
                        & (v0[a] <= v1[b]) & (t_in[a] <= t_out[b])):
                    ra = _root(parent, a)
                    rb = _root(parent, b)
                    if ra != rb:
                        parent[max(ra, rb)] = min(ra, rb)
        start = end
    for a in range(n):
        parent[a] = _root(parent, a)
    return parent


@njit(**_JIT)
def _intersections(ray, patch, u0, u1, v0, v1, t_in, t_out):
    """Results grouped into intersections, and the intersections' summaries.

    Parameters
    ----------
    ray, patch : (n,) int
    u0, u1, v0, v1, t_in, t_out : (n,) float
        The results (:class:`solidray.allhits.Hits`).

    Returns
    -------
    inter_of : (n,) int
        Intersection of each result; intersections are numbered in (ray, patch, t_in)
        order of their first result.
    first : (m,) int
        Lowest-numbered result of each intersection.
    u, v, t : (m,) float
        Means of the results' centres (summed in result order).
    t_lo, t_hi : (m,) float
        Bounding t-interval of the results.
    """
    n = ray.shape[0]
    order = _hit_order(ray, patch, t_in)
    # The results in that order, contiguous for the sweep
    s_ray = np.empty(n, np.int64)
    s_patch = np.empty(n, np.int64)
    s_box = np.empty((6, n))
    for a in range(n):
        i = order[a]
        s_ray[a] = ray[i]
        s_patch[a] = patch[i]
        s_box[0, a] = u0[i]
        s_box[1, a] = u1[i]
        s_box[2, a] = v0[i]
        s_box[3, a] = v1[i]
        s_box[4, a] = t_in[i]
        s_box[5, a] = t_out[i]
    label = _cluster(s_ray, s_patch, s_box[0], s_box[1], s_box[2], s_box[3], s_box[4],
                     s_box[5])
    # Number the clusters by their root (their first position in order)
    inter_of = np.empty(n, np.int64)
    num = np.empty(n, np.int64)
    m = 0
    for a in range(n):
        if label[a] == a:
            num[a] = m
            m += 1
        inter_of[order[a]] = num[label[a]]
    # Sums in result order, as np.bincount does; boxes as np.minimum.at / maximum.at
    cnt = np.zeros(m)
    su = np.zeros(m)
    sv = np.zeros(m)
    st = np.zeros(m)
    first = np.full(m, n, np.int64)
    t_lo = np.full(m, np.inf)
    t_hi = np.full(m, -np.inf)
    for i in range(n):
        g = inter_of[i]
        cnt[g] += 1.0
        su[g] += 0.5 * (u0[i] + u1[i])
        sv[g] += 0.5 * (v0[i] + v1[i])
        st[g] += 0.5 * (t_in[i] + t_out[i])
        if i < first[g]:
            first[g] = i
        t_lo[g] = _minimum(t_lo[g], t_in[i])
        t_hi[g] = _maximum(t_hi[g], t_out[i])
    return inter_of, first, su / cnt, sv / cnt, st / cnt, t_lo, t_hi


@njit(**_JIT)
def _polish(cp, size, mag, patch, ray, o, d, u, v, t, t_lo, t_hi, keep, done, iterations,
            residual_rel, roundoff, band, step_stop, grazing_cos):
    """Newton on S(u, v) - o - t d = 0 from the chip's averages, in place.

    Where it converges (residual at most ``residual_rel`` of the patch's size plus its
    round-off, ``roundoff`` times ``mag + |o|_inf + |t|``; (u, v) within 1 of the domain's
    centre) the root replaces the averages and widens the
    intersection's t-interval by ``band`` around it; a converged root off the domain by
    more than ``band`` (in world distance) drops the intersection (``keep``): the ray only
    passed through the chip's padding, which is what lets a crack show.  Elsewhere
    (tangencies, where the Jacobian is singular) the averages stay, and so they do where
    the ray lies in the surface (``|n . d| <= grazing_cos`` at the last step, n the unit
    normal: every point of the run solves the system, and Newton wandered along it, off
    the patch at times, which dropped the run and made an in-face ray's entry and exit of
    the edges it passed).  (u, v) end clipped to [0, 1].

    Parameters
    ----------
    cp : (P, 4, 4, 3) float
    size : (P,) float
        Diagonal of each patch's control-point box.
    mag : (P,) float
        Each patch's largest |control-point coordinate| (``PatchSet.magnitude``).
    patch, ray : (m,) int
        Of each intersection.
    o, d : (R, 3) float
        The rays; d unit length.
    u, v, t, t_lo, t_hi : (m,) float
        Updated.
    keep : (m,) bool
        Updated.
    done : (m,) bool
        Set where Newton converged.
    iterations : int
        At most this many steps...
    residual_rel, roundoff, band : float
    step_stop : float
        ...stopping after a step below this in u and v (and in t, relative to the patch's
        size).
    """
    for k in range(u.shape[0]):
        p = patch[k]
        ox, oy, oz = o[ray[k], 0], o[ray[k], 1], o[ray[k], 2]
        dx, dy, dz = d[ray[k], 0], d[ray[k], 1], d[ray[k], 2]
        uu, vv, tt = u[k], v[k], t[k]
        res = np.nan   # the residual at (uu, vv, tt), once known
        ux = uy = uz = vx = vy = vz = 0.0
        for _ in range(iterations):
            sx, sy, sz, ux, uy, uz, vx, vy, vz = eval_patch_at(cp, p, uu, vv)
            rx, ry, rz = sx - ox - tt * dx, sy - oy - tt * dy, sz - oz - tt * dz
            ok, s0, s1, s2 = _lu_solve3(ux, vx, -dx, uy, vy, -dy, uz, vz, -dz, rx, ry, rz)
            if not ok:
                break   # singular: no step, now or later
            # Damp steps that leave the neighbourhood of the patch: at most its parameter
            # domain in u and v, and its size in t (a world length: a step of one unit
            # was no damping on a 1e-3 mm patch and held back a 1e6 mm one)
            u1 = uu - _clip(s0, -1.0, 1.0)
            v1 = vv - _clip(s1, -1.0, 1.0)
            t1 = tt - _clip(s2, -size[p], size[p])
            if _same(u1, uu) and _same(v1, vv) and _same(t1, tt):
                # a fixed point: the remaining steps would repeat this one, and the
                # residual is the one just evaluated at (uu, vv, tt)
                res = _norm3(rx, ry, rz)
                break
            uu, vv, tt = u1, v1, t1
            if (abs(s0) <= step_stop and abs(s1) <= step_stop
                    and abs(s2) <= step_stop * size[p]):
                break   # converged: what is left is below round-off
        if np.isnan(res):
            sx, sy, sz, _, _, _, _, _, _ = eval_patch_at(cp, p, uu, vv)
            res = _norm3(sx - ox - tt * dx, sy - oy - tt * dy, sz - oz - tt * dz)
        floor = residual_floor(roundoff, mag[p], ox, oy, oz, tt)
        # (the normal at the last step's start: the ray along the tangent plane there?)
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        nn = _norm3(nx, ny, nz)
        lies = nn > 0.0 and abs(nx * dx + ny * dy + nz * dz) <= grazing_cos * nn
        if lies or not (np.isfinite(res) and res <= residual_rel * size[p] + floor
                        and abs(uu - 0.5) < 1.0 and abs(vv - 0.5) < 1.0):
            u[k] = _clip(u[k], 0.0, 1.0)
            v[k] = _clip(v[k], 0.0, 1.0)
            continue
        done[k] = True
        # A grazing ray can hit several separate runs of padded boxes near one crossing;
        # they all polish to the same root, so the root joins their t-intervals.
        t_lo[k] = _minimum(t_lo[k], tt - band)
        t_hi[k] = _maximum(t_hi[k], tt + band)
        # Off the domain by more than the band, measured through |Su|, |Sv| at the edge
        # (a root on the domain is never off it: no evaluation needed)
        if not (0.0 <= uu <= 1.0 and 0.0 <= vv <= 1.0):
            _, _, _, ux, uy, uz, vx, vy, vz = eval_patch_at(cp, p, _clip(uu, 0.0, 1.0),
                                                            _clip(vv, 0.0, 1.0))
            su = band / _norm3(ux, uy, uz)
            sv = band / _norm3(vx, vy, vz)
            if uu < -su or uu > 1 + su or vv < -sv or vv > 1 + sv:
                keep[k] = False
        u[k] = _clip(uu, 0.0, 1.0)
        v[k] = _clip(vv, 0.0, 1.0)
        t[k] = tt


# ---------------------------------------------------------------------------------------
# Steps 3 and 4: crossings and their classification


@njit(**_JIT)
def _merge(order, ray, solid, t_lo, t_hi):
    # Crossing id per intersection (-1 where not in order): overlapping t-intervals of one
    # (ray, solid) chain up
    n = order.shape[0]
    gid = np.full(ray.shape[0], -1, np.int64)
    g = -1
    reach = -np.inf
    last_r = -1
    last_s = -1
    for a in range(n):
        i = order[a]
        if ray[i] != last_r or solid[i] != last_s or t_lo[i] > reach:
            g += 1
            reach = t_hi[i]
            last_r = ray[i]
            last_s = solid[i]
        else:
            reach = max(reach, t_hi[i])
        gid[i] = g
    return gid, g + 1


@njit(**_JIT)
def _crossings(keep, ray, solid, t, t_lo, t_hi):
    """Kept intersections merged into crossings, with the crossings' summaries.

    Parameters
    ----------
    keep : (m,) bool
    ray, solid : (m,) int
        Of each intersection, ``ray`` non-decreasing.
    t, t_lo, t_hi : (m,) float

    Returns
    -------
    group : (m,) int
        Crossing of each intersection (-1 where not kept); crossings are numbered in
        (ray, solid, t_lo) order.
    first : (g,) int
        The first intersection (in that order) of each crossing.
    t, t_lo, t_hi : (g,) float
        Mean t of its intersections (summed in that order) and bounding t-interval.
    """
    kept = np.nonzero(keep)[0]
    korder = _order_by_ray(kept, ray, solid, t_lo)
    group, n_groups = _merge(korder, ray, solid, t_lo, t_hi)
    cnt = np.zeros(n_groups)
    g_t = np.zeros(n_groups)
    g_first = np.full(n_groups, -1, np.int64)
    g_lo = np.full(n_groups, np.inf)
    g_hi = np.full(n_groups, -np.inf)
    for a in range(korder.shape[0]):
        i = korder[a]
        g = group[i]
        cnt[g] += 1.0
        g_t[g] += t[i]
        if g_first[g] < 0:
            g_first[g] = i
        g_lo[g] = _minimum(g_lo[g], t_lo[i])
        g_hi[g] = _maximum(g_hi[g], t_hi[i])
    return group, g_first, g_t / cnt, g_lo, g_hi


@njit(**_JIT)
def _classify(cp, sign, ray, patch, u0, u1, v0, v1, t_in, t_out, normal, d, crossing,
              n_groups, grazing_cos, degenerate_rel):
    """Net of each crossing (+1 entry, -1 exit, 0 touch) from its results' exact normals.

    Along the ray, the first and the last result of a crossing that is not grazing tell
    which side the ray comes from and goes to: ``(side_first + side_last) // 2`` with
    side = -sign(n . d), 0 where ``|n . d| <= grazing_cos``.

    Parameters
    ----------
    cp : (P, 4, 4, 3) float
    sign : (P,) float
        Orientation of each patch.
    ray, patch : (n,) int
    u0, u1, v0, v1, t_in, t_out : (n,) float
    normal : (n, 3) float
        The results (:class:`solidray.allhits.Hits`).
    d : (R, 3) float
        Unit directions.
    crossing : (n,) int
        Crossing of each result, -1 for results of dropped intersections.
    n_groups : int
    grazing_cos, degenerate_rel : float

    Returns
    -------
    (n_groups,) int
    """
    def side(i):
        # -sign(n . d) of result i, 0 where grazing
        cosd = _result_cos(cp, sign, ray, patch, u0, u1, v0, v1, normal, d, i,
                           degenerate_rel)
        if cosd < -grazing_cos:
            return 1
        if cosd > grazing_cos:
            return -1
        return 0

    # The first and last result of each crossing in (t, result) order (a stable sort's);
    # where neither is grazing they are the answer, and only they need a normal
    n = ray.shape[0]
    lo_t = np.empty(n_groups)
    lo_i = np.full(n_groups, -1, np.int64)
    hi_t = np.empty(n_groups)
    hi_i = np.full(n_groups, -1, np.int64)
    for i in range(n):
        g = crossing[i]
        if g < 0:
            continue
        ti = 0.5 * (t_in[i] + t_out[i])
        if lo_i[g] < 0 or _before(0, ti, 0, lo_t[g]):
            lo_t[g], lo_i[g] = ti, i
        if hi_i[g] < 0 or not _before(0, ti, 0, hi_t[g]):
            hi_t[g], hi_i[g] = ti, i
    f_side = np.zeros(n_groups, np.int64)
    l_side = np.zeros(n_groups, np.int64)
    full = np.zeros(n_groups, np.bool_)
    any_full = False
    for g in range(n_groups):
        f_side[g] = side(lo_i[g])
        l_side[g] = f_side[g] if hi_i[g] == lo_i[g] else side(hi_i[g])
        if f_side[g] == 0 or l_side[g] == 0:
            full[g] = True
            any_full = True
    if not any_full:
        return (f_side + l_side) // 2
    # Crossings with a grazing end: the first and last non-grazing result, all evaluated
    for g in range(n_groups):
        if full[g]:
            lo_i[g] = -1
            hi_i[g] = -1
            f_side[g] = 0
            l_side[g] = 0
    for i in range(n):
        g = crossing[i]
        if g < 0 or not full[g]:
            continue
        s = side(i)
        if s == 0:
            continue
        ti = 0.5 * (t_in[i] + t_out[i])
        if lo_i[g] < 0 or _before(0, ti, 0, lo_t[g]):
            f_side[g], lo_t[g], lo_i[g] = s, ti, i
        if hi_i[g] < 0 or not _before(0, ti, 0, hi_t[g]):
            l_side[g], hi_t[g], hi_i[g] = s, ti, i
    return (f_side + l_side) // 2


@njit(**_JIT)
def _grazing_runs(cp, sign, ray, patch, u0, u1, v0, v1, normal, d, crossing, ask,
                  grazing_cos, degenerate_rel):
    """(n_groups,) bool: which of the crossings ``ask`` ((n_groups,) bool) hold a grazing
    result (exact outward normal with ``|n . d| <= grazing_cos``, as :func:`_classify`
    tells): the ray runs along the surface there.  Arguments as :func:`_classify`."""
    out = np.zeros(ask.shape[0], np.bool_)
    for i in range(ray.shape[0]):
        g = crossing[i]
        if g < 0 or not ask[g] or out[g]:
            continue
        if abs(_result_cos(cp, sign, ray, patch, u0, u1, v0, v1, normal, d, i,
                           degenerate_rel)) <= grazing_cos:
            out[g] = True
    return out


@njit(**_JIT)
def _folded(sign, ray, patch, normal, d, crossing, n_groups):
    """(n_groups,) bool: the crossing has results whose oriented chip normals point both
    with and against the ray (``sign * n . d`` of both signs)."""
    pos = np.zeros(n_groups, np.bool_)
    neg = np.zeros(n_groups, np.bool_)
    for i in range(ray.shape[0]):
        g = crossing[i]
        if g < 0:
            continue
        r = ray[i]
        c = sign[patch[i]] * _dot3(normal[i, 0], normal[i, 1], normal[i, 2], d[r, 0], d[r, 1],
                                   d[r, 2])
        if c > 0.0:
            pos[g] = True
        elif c < 0.0:
            neg[g] = True
    return pos & neg


# ---------------------------------------------------------------------------------------
# Step 5: winding


@njit(**_JIT)
def _wind(ray, solid, t, kind, outside_box, n_rays):
    # Crossings sorted by (ray, solid, t).  Returns spans and inconsistency codes.
    n = ray.shape[0]
    cap = n // 2 + 1
    s_ray = np.empty(cap, np.int64)
    s_solid = np.empty(cap, np.int64)
    s_in = np.empty(cap)
    s_out = np.empty(cap)
    bad_ray = np.empty(n + 1, np.int64)
    bad_solid = np.empty(n + 1, np.int64)
    bad_code = np.empty(n + 1, np.int64)
    ns = 0
    nb = 0
    a = 0
    while a < n:
        b = a
        while b < n and ray[b] == ray[a] and solid[b] == solid[a]:
            b += 1
        total = 0
        for k in range(a, b):
            total += kind[k]
        count = -total
        code = -1
        if count < 0:
            code = 2
        elif count > 1:
            code = 1
        elif count == 1 and outside_box[a]:
            code = 3
        if code < 0:
            # Walk the crossings, opening and closing spans
            open_t = 0.0
            for k in range(a, b):
                before = count
                count += kind[k]
                if count < 0:
                    code = 0
                    break
                if count > 1:
                    code = 1
                    break
                if before == 0 and count == 1:
                    open_t = t[k]
                elif before == 1 and count == 0:
                    if ns == s_ray.shape[0]:
                        grow = 2 * ns
                        s_ray2 = np.empty(grow, np.int64)
                        s_solid2 = np.empty(grow, np.int64)
                        s_in2 = np.empty(grow)
                        s_out2 = np.empty(grow)
                        s_ray2[:ns] = s_ray[:ns]
                        s_solid2[:ns] = s_solid[:ns]
                        s_in2[:ns] = s_in[:ns]
                        s_out2[:ns] = s_out[:ns]
                        s_ray, s_solid, s_in, s_out = s_ray2, s_solid2, s_in2, s_out2
                    s_ray[ns] = ray[a]
                    s_solid[ns] = solid[a]
                    s_in[ns] = open_t
                    s_out[ns] = t[k]
                    ns += 1
        if code >= 0:
            bad_ray[nb] = ray[a]
            bad_solid[nb] = solid[a]
            bad_code[nb] = code
            nb += 1
        a = b
    return (s_ray[:ns], s_solid[:ns], s_in[:ns], s_out[:ns], bad_ray[:nb], bad_solid[:nb],
            bad_code[:nb])


# ---------------------------------------------------------------------------------------
# The whole pipeline for one cast


def _source_parts(source):
    """(PatchSet, face_contains or None, edge band) of an array, PatchSet or model.

    The edge band is how far apart neighbouring patches may be: round-off
    (``EDGE_BAND_REL`` of the length scale) for patch sets, the fit tolerance for a model
    imported from CAD, whose faces are fitted independently (or the CAD model's own gaps
    at its edges where larger: ``Model.edge_band``).
    """
    if isinstance(source, PatchSet):
        ps, fc, tol = source, None, 0.0
    elif hasattr(source, "patches") and isinstance(source.patches, PatchSet):
        ps, fc = source.patches, getattr(source, "face_contains", None)
        tol = float(getattr(source, "edge_band", None) or getattr(source, "tolerance", 0.0)
                    or 0.0)
    else:
        ps, fc, tol = PatchSet.from_patches(source), None, 0.0
    band = max(tol, tolerances.EDGE_BAND_REL * ps.length_scale)
    return ps, fc, band


def crossings_from_hits(hits: Hits, patches: PatchSet, origins, directions, *,
                        face_contains=None, refine=True, band=0.0) -> Crossings:
    """Group a cast's result subpatches into classified crossings (steps 1 to 4).

    Parameters
    ----------
    hits : Hits
        From :func:`solidray.allhits.all_hits` on ``patches.control_points``.
    patches : PatchSet
    origins, directions : (R, 3) float
        The rays of the cast; directions unit length.
    face_contains : callable, optional
        ``face_contains(face_ids (n,), u (n,), v (n,)) -> (n,) bool``, the trim test.
    refine : bool
        Polish each intersection by Newton on its patch.
    band : float
        World distance beyond a patch's edge within which a polished root still counts as
        on the patch (neighbouring patches meet only to within this).
    """
    cp_all = np.ascontiguousarray(patches.control_points, dtype=np.float64)
    n = len(hits)
    if n == 0:
        z = np.zeros(0)
        zi = np.zeros(0, np.int64)
        return Crossings(zi, zi, zi, z, z, z, zi, z, z, np.zeros((0, 3)), np.zeros(0, bool),
                         np.zeros(0, bool))
    o = np.ascontiguousarray(origins, dtype=np.float64)
    d = np.ascontiguousarray(directions, dtype=np.float64)
    h_ray = np.ascontiguousarray(hits.ray, dtype=np.int64)
    h_patch = np.ascontiguousarray(hits.patch, dtype=np.int64)
    # Step 1: intersections within each (ray, patch)
    inter_of, first, iu, iv, it, t_lo, t_hi = _intersections(
        h_ray, h_patch, hits.u0, hits.u1, hits.v0, hits.v1, hits.t_in, hits.t_out)
    i_ray = h_ray[first]
    i_patch = h_patch[first]
    keep = np.ones(first.shape[0], bool)
    done = np.zeros(first.shape[0], bool)
    if refine:
        size = patches.boxes[0]
        _polish(cp_all, size, patches.magnitude, i_patch, i_ray, o, d, iu, iv, it, t_lo,
                t_hi, keep, done, tolerances.NEWTON_STEPS, tolerances.NEWTON_RESIDUAL_REL,
                tolerances.NEWTON_ROUNDOFF, float(band), tolerances.NEWTON_STEP_STOP,
                tolerances.GRAZING_COS)
    # Step 2: trimming
    face = patches.face[i_patch]
    trimmed = face >= 0
    if face_contains is not None and trimmed.any():
        pm = patches.param_map[i_patch[trimmed]]
        fu = pm[:, 0] + iu[trimmed] * (pm[:, 1] - pm[:, 0])
        fv = pm[:, 2] + iv[trimmed] * (pm[:, 3] - pm[:, 2])
        keep[trimmed] &= np.asarray(face_contains(face[trimmed], fu, fv), bool)
    # Step 3: crossings of each (ray, solid)
    i_solid = np.ascontiguousarray(patches.solid[i_patch], dtype=np.int64)
    group, g_first, g_t, g_lo, g_hi = _crossings(keep, i_ray, i_solid, it, t_lo, t_hi)
    # Step 4: classification from the results' exact outward normals
    sign = np.ascontiguousarray(patches.sign, dtype=np.float64)
    net = _classify(cp_all, sign, h_ray, h_patch, hits.u0, hits.u1, hits.v0, hits.v1,
                    hits.t_in, hits.t_out, np.ascontiguousarray(hits.normal, dtype=np.float64),
                    d, group[inter_of], g_first.shape[0], tolerances.GRAZING_COS,
                    tolerances.DEGENERATE_NORMAL_REL)
    # Summaries per crossing: mean t of its intersections, the first one's patch and (u, v)
    fp = i_patch[g_first]
    gu, gv = iu[g_first], iv[g_first]
    gn = _outward_normals(cp_all, fp, sign[fp], gu, gv,
                          np.ascontiguousarray(hits.normal[first[g_first]], dtype=np.float64),
                          tolerances.DEGENERATE_NORMAL_REL)
    kept = group >= 0
    polished = np.bincount(group[kept], weights=~done[kept],
                           minlength=g_first.shape[0]) == 0
    # An entry or exit that runs along the surface (a ray lying in a face for a stretch,
    # then going in or out): the interior begins after the run, or ends where it begins;
    # its average would put it mid-run
    ask = ~polished & (net != 0)
    if ask.any():
        run = _grazing_runs(cp_all, sign, h_ray, h_patch, hits.u0, hits.u1, hits.v0,
                            hits.v1, np.ascontiguousarray(hits.normal, dtype=np.float64), d,
                            group[inter_of], ask, tolerances.GRAZING_COS,
                            tolerances.DEGENERATE_NORMAL_REL)
        # (where the run meets a face across the ray, at an edge, Newton's root there is
        # the run's end: the first or last root, if it lies within one result box of that
        # end of the results' bracket; else the bracket's end)
        pol = kept & done
        G = g_first.shape[0]
        first_root = np.full(G, np.inf)
        last_root = np.full(G, -np.inf)
        np.minimum.at(first_root, group[pol], it[pol])
        np.maximum.at(last_root, group[pol], it[pol])
        rg = group[inter_of]
        box = np.zeros(G)
        np.maximum.at(box, rg[rg >= 0], (hits.t_out - hits.t_in)[rg >= 0])
        enter = np.where(last_root >= g_hi - box, last_root, g_hi)
        leave = np.where(first_root <= g_lo + box, first_root, g_lo)
        g_t = np.where(run & (net > 0), enter, np.where(run & (net < 0), leave, g_t))
    folded = _folded(sign, h_ray, h_patch,
                     np.ascontiguousarray(hits.normal, dtype=np.float64), d, group[inter_of],
                     g_first.shape[0])
    return Crossings(ray=i_ray[g_first], solid=i_solid[g_first], patch=fp, t=g_t, t_lo=g_lo,
                     t_hi=g_hi, kind=net, u=gu, v=gv, normal=gn, folded=folded,
                     polished=polished)


@njit(**_JIT)
def _patch_boxes(cp, solid, n_solids):
    """Control-point boxes: each patch's diagonal and each solid's box.

    Parameters
    ----------
    cp : (P, 4, 4, 3) float
    solid : (P,) int
    n_solids : int

    Returns
    -------
    size : (P,) float
        Diagonal of each patch's box (as np.linalg.norm of max - min).
    lo, hi : (n_solids, 3) float
    """
    n = cp.shape[0]
    size = np.empty(n)
    lo = np.full((n_solids, 3), np.inf)
    hi = np.full((n_solids, 3), -np.inf)
    e = np.empty(3)
    for p in range(n):
        for c in range(3):
            a = cp[p, 0, 0, c]
            b = a
            for i in range(4):
                for j in range(4):
                    a = _minimum(a, cp[p, i, j, c])
                    b = _maximum(b, cp[p, i, j, c])
            e[c] = b - a
            lo[solid[p], c] = _minimum(lo[solid[p], c], a)
            hi[solid[p], c] = _maximum(hi[solid[p], c], b)
        size[p] = _norm3(e[0], e[1], e[2])
    return size, lo, hi


def _cast(patches, face_contains, band, o, d, cfg, bvh, threads, refine, outside_fn):
    hits = all_hits(patches, o, d, cfg, bvh=bvh, threads=threads)
    cr = crossings_from_hits(hits, patches, o, d, face_contains=face_contains, refine=refine,
                             band=band)
    order = _lexsort3(cr.ray, cr.solid, cr.t)
    cr = cr.take(order)
    outside = outside_fn(cr.ray, cr.solid)
    wound = _wind(cr.ray, cr.solid, cr.t, cr.kind.astype(np.int64), outside, o.shape[0])
    return hits, cr, wound


def _farthest_origin(o, lo, hi) -> float:
    """The largest distance of a point of ``o (R, 3)`` from the box around the solids'
    boxes ``lo, hi (S, 3)``, in its diagonals (0 inside it)."""
    if o.shape[0] == 0 or lo.shape[0] == 0:
        return 0.0      # (no patches: nothing to place a ray by)
    lo, hi = lo.min(axis=0), hi.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if not diag > 0.0:
        return 0.0      # (all at one point: likewise)
    gap = np.maximum(np.maximum(lo - o, o - hi), 0.0)
    far = float(np.sqrt((gap * gap).sum(axis=1)).max())
    return far / diag


def spans(source, origins, directions, config: KernelConfig | None = None, *, bvh=None,
          threads=None, refine=True, origins_outside=None, repair=True,
          repair_config: KernelConfig | None = None) -> Spans:
    """Entry/exit spans of rays through closed, outward-oriented solids.

    Parameters
    ----------
    source : (P, 4, 4, 3) float, PatchSet, or a model
        Untrimmed patches of one closed solid, a PatchSet (solid, face, orientation per
        patch), or an object with ``patches`` (PatchSet) and ``face_contains`` (trims), such
        as :func:`solidray.cad_import.load_step`'s model.
    origins, directions : (R, 3) float
        Rays; directions need not be unit length (t is along the unit direction).
    config : KernelConfig, optional
        The chip's parameters (all mode is required; default ``KernelConfig()``).
    bvh : Bvh, optional
        Reused :func:`solidray.allhits.build_bvh` of the patches.
    threads : int, optional
    refine : bool
        Polish crossings by Newton on the patch (t error ~1e-15 instead of ~2**-D).
    origins_outside : bool, optional
        True: every origin is known to be outside every solid.  None (default): an origin
        outside a solid's box is outside it; inside the box the count at the origin
        follows from the crossings.
    repair : bool
        Re-cast inconsistent rays from nudged origins (``REPAIR_ATTEMPTS`` times at most,
        after the ``repair_config`` cast if any).
    repair_config : KernelConfig, optional
        With ``repair``, first re-cast with this configuration, from their own origins, the
        rays that are inconsistent and those with a touch, a folded or (``refine``) an
        unpolished crossing (a deeper chip than ``config``: a shallow search can leave two
        crossings of a grazing ray in one result box, and call them a touch or one
        crossing, or start Newton too far away); nudge only the rays it leaves
        inconsistent (cast with it too).

    Returns
    -------
    Spans
    """
    cfg = KernelConfig() if config is None else config
    if cfg.nearest:
        raise ValueError("spans need the chip's all-intersections mode, not nearest")
    patches, face_contains, band = _source_parts(source)
    o, d = check_rays(origins, directions)
    big = max(patches.coordinate_range[0], _max_abs(o))
    if big > tolerances.SPANS_COORDINATE_MAX:
        raise ValueError(f"a coordinate is {big:.3g}: beyond "
                         f"{tolerances.SPANS_COORDINATE_MAX:.3g} (2**240) the crossings' "
                         f"normals and Newton steps overflow; scale the model")
    _, lo, hi = patches.boxes   # each solid's control-point box
    far = _farthest_origin(o, lo, hi)
    if far > tolerances.SPANS_ORIGIN_DISTANCE_MAX_REL:
        raise ValueError(f"a ray origin is {far:.3g} times the model's size from it: float64 "
                         f"places such a ray near the model only to {far * 2.0 ** -53:.2g} of "
                         f"its size; start the rays closer (within "
                         f"{tolerances.SPANS_ORIGIN_DISTANCE_MAX_REL:.3g} sizes)")
    if bvh is None:
        bvh = build_bvh(patches.control_points)

    def outside_fn(o_now):
        def f(ray, solid):
            if origins_outside:
                return np.ones(ray.shape[0], bool)
            p = o_now[ray]
            return np.any((p < lo[solid]) | (p > hi[solid]), axis=1)
        return f

    hits, cr, wound = _cast(patches, face_contains, band, o, d, cfg, bvh, threads, refine, outside_fn(o))
    n_hits = len(hits)
    n_reduced = int(hits.reduced.sum())
    s_ray, s_solid, s_in, s_out, b_ray, b_solid, b_code = wound
    detected = int(np.unique(b_ray).size)
    broken = np.unique(b_ray)
    redo = broken
    deep = repair and repair_config is not None
    if deep:
        if repair_config.nearest:
            raise ValueError("repair_config needs the all-intersections mode")
        # Crossings the shallow chip may have merged: touches and folded boxes
        # (and, polishing, crossings where Newton did not converge from the chip's box)
        suspect = (cr.kind == 0) | cr.folded
        if refine:
            suspect |= ~cr.polished
        redo = np.union1d(broken, cr.ray[suspect])
    drop = redo if repair else broken
    cr_keep = ~np.isin(cr.ray, drop)
    s_keep = ~np.isin(s_ray, drop)
    parts = [(s_ray[s_keep], s_solid[s_keep], s_in[s_keep], s_out[s_keep])]
    cparts = [cr.take(cr_keep)]
    nudge = np.zeros_like(o)
    repaired = 0
    deepened = int(redo.size - broken.size) if deep else 0
    if repair and redo.size:
        # Re-cast: first as they are with the deeper chip (if any), then from origins
        # moved across the direction, each time the rays still broken
        scale = patches.length_scale
        rcfg = repair_config if deep else cfg
        todo = redo
        tries = ([0] if deep else []) + list(range(1, tolerances.REPAIR_ATTEMPTS + 1))
        for attempt in tries:
            if todo.size == 0:
                break
            dd = d[todo]
            if attempt == 0:
                off = np.zeros((todo.size, 3))
            else:
                helper = np.where(np.abs(dd[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
                e1 = np.cross(dd, helper)
                e1 /= np.linalg.norm(e1, axis=1)[:, None]
                e2 = np.cross(dd, e1)
                ang = 2.399963229728653 * attempt  # golden angle: a new side each try
                off = (np.cos(ang) * e1 + np.sin(ang) * e2) * (tolerances.NUDGE_REL * scale * attempt)
            o2 = o[todo] + off
            _, cr2, w2 = _cast(patches, face_contains, band, o2, dd, rcfg, bvh, threads, refine, outside_fn(o2))
            r2, so2, i2, x2, br2, bs2, bc2 = w2
            good = np.setdiff1d(np.arange(todo.size), br2)
            sel = np.isin(r2, good)
            parts.append((todo[r2[sel]], so2[sel], i2[sel], x2[sel]))
            csel = np.isin(cr2.ray, good)
            cparts.append(cr2.take(csel, rays=todo))
            nudge[todo[good]] = off[good]
            repaired += int(np.isin(todo[good], broken).sum())
            todo = todo[np.unique(br2)] if br2.size else todo[:0]
        # Rays that were consistent and only suspect keep their first cast if no re-cast
        # resolved them; the others still broken are reported with their first cast's
        # reasons
        back = np.setdiff1d(todo, broken)
        if back.size:
            sb = np.isin(s_ray, back)
            parts.append((s_ray[sb], s_solid[sb], s_in[sb], s_out[sb]))
            cb = np.isin(cr.ray, back)
            cparts.append(cr.take(cb))
        still = np.isin(b_ray, todo)
        b_ray, b_solid, b_code = b_ray[still], b_solid[still], b_code[still]
    ray = np.concatenate([p[0] for p in parts])
    solid = np.concatenate([p[1] for p in parts])
    t_in = np.concatenate([p[2] for p in parts])
    t_out = np.concatenate([p[3] for p in parts])
    order = _lexsort3(ray, solid, t_in)
    crs = Crossings.concatenate(cparts)
    crs = crs.take(_lexsort3(crs.ray, crs.solid, crs.t))
    reason = np.array([REASONS[c] for c in b_code], dtype=object)
    return Spans(ray=ray[order], solid=solid[order], t_enter=t_in[order], t_exit=t_out[order],
                 inconsistent=b_ray, inconsistent_solid=b_solid, reason=reason,
                 repaired=repaired, detected=detected, deepened=deepened, nudge=nudge,
                 crossings=crs, n_rays=o.shape[0],
                 n_solids=patches.n_solids, hits=n_hits, reduced=n_reduced)
