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
   never integrated silently.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from . import tolerances
from .allhits import Hits, all_hits, build_bvh, check_rays
from .bezier import patch_derivatives
from .kernel import KernelConfig
from .kernel._chip import JIT
from .patchset import PatchSet

__all__ = ["Spans", "Crossings", "spans", "crossings_from_hits", "patch_derivatives"]

#: Reasons a ray is inconsistent, by code.
REASONS = ("count goes negative", "count exceeds one", "count does not return to zero",
           "origin outside the solid's box but count starts inside")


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

    def __len__(self):
        return self.ray.shape[0]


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
    nudge : (R, 3) float
        Offset added to each ray's origin by the repair (zero for most rays).
    crossings : Crossings
        Of the consistent casts.
    n_rays, n_solids : int
    hits : int
        Result subpatches the chip reported (all casts).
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
# Patch evaluation (float64, vectorized)


def _outward_normals(cp, index, sign, u, v, fallback):
    """Unit outward normals ``sign (Su x Sv)``; ``fallback`` where that vanishes (poles)."""
    _, Su, Sv = patch_derivatives(cp, u, v, index)
    n = np.cross(Su, Sv)
    nn = np.linalg.norm(n, axis=1)
    scale = np.linalg.norm(Su, axis=1) * np.linalg.norm(Sv, axis=1)
    good = nn > tolerances.DEGENERATE_NORMAL_REL * scale
    out = np.where(good[:, None], n / np.where(good, nn, 1.0)[:, None], fallback)
    return out * sign[:, None]


# ---------------------------------------------------------------------------------------
# Step 1: intersections within a patch


@njit(**JIT)
def _cluster(order, ray, patch, u0, u1, v0, v1, t_in, t_out):
    # Union-find over results of one (ray, patch), swept in t_in order
    n = order.shape[0]
    parent = np.arange(n)

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    start = 0
    while start < n:
        end = start
        r0 = ray[order[start]]
        p0 = patch[order[start]]
        while end < n and ray[order[end]] == r0 and patch[order[end]] == p0:
            end += 1
        for a in range(start, end):
            ia = order[a]
            for b in range(a + 1, end):
                ib = order[b]
                if t_in[ib] > t_out[ia]:
                    break
                if (u0[ib] <= u1[ia] and u0[ia] <= u1[ib] and v0[ib] <= v1[ia]
                        and v0[ia] <= v1[ib] and t_in[ia] <= t_out[ib]):
                    ra = find(a)
                    rb = find(b)
                    if ra != rb:
                        parent[max(ra, rb)] = min(ra, rb)
        start = end
    label = np.empty(n, np.int64)
    for a in range(n):
        label[a] = find(a)
    return label


def _refine(cp, index, o, d, u, v, t, iterations):
    """Newton on S(u, v) - o - t d = 0 from the chip's averages.

    Returns the polished (u, v, t) where it converged (residual below
    ``NEWTON_RESIDUAL_REL`` of the patch size) and the averages elsewhere (tangencies,
    where the Jacobian is singular), with the mask of convergence.  The polished (u, v) may
    lie off [0, 1]^2: the caller decides what that means.
    """
    uu, vv, tt = u.copy(), v.copy(), t.copy()
    for _ in range(iterations):
        S, Su, Sv = patch_derivatives(cp, uu, vv, index)
        F = S - o - tt[:, None] * d
        J = np.stack([Su, Sv, -d], axis=-1)
        det = np.linalg.det(J)
        ok = np.isfinite(det) & (det != 0.0)
        step = np.zeros_like(F)
        if ok.any():
            step[ok] = np.linalg.solve(J[ok], F[ok][..., None])[..., 0]
        # Damp steps that leave the neighbourhood of the patch
        step = np.clip(step, -1.0, 1.0)
        uu -= step[:, 0]
        vv -= step[:, 1]
        tt -= step[:, 2]
    S, _, _ = patch_derivatives(cp, uu, vv, index)
    res = np.linalg.norm(S - o - tt[:, None] * d, axis=1)
    size_all = np.linalg.norm(cp.max(axis=(1, 2)) - cp.min(axis=(1, 2)), axis=1)
    size = size_all[index]
    good = (np.isfinite(res) & (res <= tolerances.NEWTON_RESIDUAL_REL * size)
            & (np.abs(uu - 0.5) < 1.0) & (np.abs(vv - 0.5) < 1.0))
    return np.where(good, uu, u), np.where(good, vv, v), np.where(good, tt, t), good


# ---------------------------------------------------------------------------------------
# Steps 3 and 4: crossings and their classification


@njit(**JIT)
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


@njit(**JIT)
def _classify(order, group, side, n_groups):
    # Net of each crossing from its first and last non-grazing results along the ray
    first = np.zeros(n_groups, np.int64)
    last = np.zeros(n_groups, np.int64)
    for a in range(order.shape[0]):
        r = order[a]
        s = side[r]
        if s == 0:
            continue
        g = group[r]
        if first[g] == 0:
            first[g] = s
        last[g] = s
    return (first + last) // 2


# ---------------------------------------------------------------------------------------
# Step 5: winding


@njit(**JIT)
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
    imported from CAD, whose faces are fitted independently.
    """
    if isinstance(source, PatchSet):
        ps, fc, tol = source, None, 0.0
    elif hasattr(source, "patches") and isinstance(source.patches, PatchSet):
        ps, fc, tol = source.patches, getattr(source, "face_contains", None), float(getattr(source, "tolerance", 0.0) or 0.0)
    else:
        ps, fc, tol = PatchSet.from_patches(source), None, 0.0
    band = max(tol, tolerances.EDGE_BAND_REL * tolerances.length_scale(ps.control_points))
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
    cp_all = patches.control_points
    n = len(hits)
    if n == 0:
        z = np.zeros(0)
        zi = np.zeros(0, np.int64)
        return Crossings(zi, zi, zi, z, z, z, zi, z, z, np.zeros((0, 3)))
    # Step 1: intersections within each (ray, patch)
    order = np.lexsort((hits.t_in, hits.patch, hits.ray))
    lab = _cluster(order, hits.ray, hits.patch, hits.u0, hits.u1, hits.v0, hits.v1,
                   hits.t_in, hits.t_out)
    _, inter = np.unique(lab, return_inverse=True)
    inter_of = np.empty(n, np.int64)
    inter_of[order] = inter
    m = int(inter.max()) + 1
    cnt = np.bincount(inter_of, minlength=m).astype(float)

    def mean(x):
        return np.bincount(inter_of, weights=x, minlength=m) / cnt

    first = np.full(m, n, np.int64)
    np.minimum.at(first, inter_of, np.arange(n))
    i_ray = hits.ray[first]
    i_patch = hits.patch[first]
    iu, iv, it = mean(hits.u), mean(hits.v), mean(hits.t)
    ubox = np.column_stack([np.full(m, np.inf), np.full(m, -np.inf)])
    vbox = ubox.copy()
    tbox = ubox.copy()
    np.minimum.at(ubox[:, 0], inter_of, hits.u0)
    np.maximum.at(ubox[:, 1], inter_of, hits.u1)
    np.minimum.at(vbox[:, 0], inter_of, hits.v0)
    np.maximum.at(vbox[:, 1], inter_of, hits.v1)
    np.minimum.at(tbox[:, 0], inter_of, hits.t_in)
    np.maximum.at(tbox[:, 1], inter_of, hits.t_out)
    o = np.asarray(origins, float)
    d = np.asarray(directions, float)
    keep = np.ones(m, bool)
    if refine:
        iu, iv, it, conv = _refine(cp_all, i_patch, o[i_ray], d[i_ray], iu, iv, it,
                                   tolerances.NEWTON_STEPS)
        # A grazing ray can hit several separate runs of padded boxes near one crossing;
        # they all polish to the same root, so the root joins their t-intervals.
        tbox[conv, 0] = np.minimum(tbox[conv, 0], it[conv] - band)
        tbox[conv, 1] = np.maximum(tbox[conv, 1], it[conv] + band)
        # A polished root off the patch's domain (by more than the band) is no hit: the
        # ray only passed through the chip's padding.  This is what lets a crack show.
        _, Su, Sv = patch_derivatives(cp_all, np.clip(iu, 0, 1), np.clip(iv, 0, 1), i_patch)
        with np.errstate(divide="ignore"):
            su = band / np.linalg.norm(Su, axis=1)
            sv = band / np.linalg.norm(Sv, axis=1)
        off = (iu < -su) | (iu > 1 + su) | (iv < -sv) | (iv > 1 + sv)
        keep &= ~(conv & off)
        iu = np.clip(iu, 0.0, 1.0)
        iv = np.clip(iv, 0.0, 1.0)
    # Step 2: trimming
    face = patches.face[i_patch]
    trimmed = face >= 0
    if face_contains is not None and trimmed.any():
        pm = patches.param_map[i_patch[trimmed]]
        fu = pm[:, 0] + iu[trimmed] * (pm[:, 1] - pm[:, 0])
        fv = pm[:, 2] + iv[trimmed] * (pm[:, 3] - pm[:, 2])
        keep[trimmed] &= np.asarray(face_contains(face[trimmed], fu, fv), bool)
    # Step 3: crossings of each (ray, solid)
    i_solid = patches.solid[i_patch]
    kept = np.nonzero(keep)[0]
    korder = kept[np.lexsort((tbox[kept, 0], i_solid[kept], i_ray[kept]))]
    g_of, n_groups = _merge(korder, i_ray, i_solid, tbox[:, 0], tbox[:, 1])
    gid = g_of
    # Step 4: classification from the results' exact outward normals
    res_keep = keep[inter_of]
    r_idx = np.nonzero(res_keep)[0]
    r_patch = hits.patch[r_idx]
    nrm = _outward_normals(cp_all, r_patch, patches.sign[r_patch].astype(float), hits.u[r_idx],
                           hits.v[r_idx], hits.normal[r_idx])
    cosd = np.einsum("ij,ij->i", nrm, d[hits.ray[r_idx]])
    side = np.where(cosd < -tolerances.GRAZING_COS, 1, np.where(cosd > tolerances.GRAZING_COS, -1, 0))
    r_group = gid[inter_of[r_idx]]
    rord = np.lexsort((hits.t[r_idx], r_group))
    net = _classify(rord, r_group, side.astype(np.int64), n_groups)
    # Summaries per crossing: mean t of its intersections, the first one's patch and (u, v)
    gcnt = np.bincount(g_of[korder], minlength=n_groups).astype(float)
    g_t = np.bincount(g_of[korder], weights=it[korder], minlength=n_groups) / gcnt
    g_first = np.full(n_groups, -1, np.int64)
    # korder is sorted by t_lo within (ray, solid): the first member of each crossing
    starts = np.r_[True, np.diff(g_of[korder]) != 0]
    g_first[g_of[korder][starts]] = korder[starts]
    g_lo = np.full(n_groups, np.inf)
    g_hi = np.full(n_groups, -np.inf)
    np.minimum.at(g_lo, g_of[korder], tbox[korder, 0])
    np.maximum.at(g_hi, g_of[korder], tbox[korder, 1])
    fp = i_patch[g_first]
    gn = _outward_normals(cp_all, fp, patches.sign[fp].astype(float), iu[g_first], iv[g_first],
                          hits.normal[first[g_first]])
    return Crossings(ray=i_ray[g_first], solid=i_solid[g_first], patch=fp, t=g_t, t_lo=g_lo,
                     t_hi=g_hi, kind=net, u=iu[g_first], v=iv[g_first], normal=gn)


def _solid_boxes(patches: PatchSet):
    lo = np.full((patches.n_solids, 3), np.inf)
    hi = np.full((patches.n_solids, 3), -np.inf)
    np.minimum.at(lo, patches.solid, patches.control_points.min(axis=(1, 2)))
    np.maximum.at(hi, patches.solid, patches.control_points.max(axis=(1, 2)))
    return lo, hi


def _cast(patches, face_contains, band, o, d, cfg, bvh, threads, refine, outside_fn):
    hits = all_hits(patches.control_points, o, d, cfg, bvh=bvh, threads=threads)
    cr = crossings_from_hits(hits, patches, o, d, face_contains=face_contains, refine=refine,
                             band=band)
    order = np.lexsort((cr.t, cr.solid, cr.ray))
    cr = Crossings(*(getattr(cr, f)[order] for f in Crossings.__dataclass_fields__))
    outside = outside_fn(cr.ray, cr.solid)
    wound = _wind(cr.ray, cr.solid, cr.t, cr.kind.astype(np.int64), outside, o.shape[0])
    return hits, cr, wound


def spans(source, origins, directions, config: KernelConfig | None = None, *, bvh=None,
          threads=None, refine=True, origins_outside=None, repair=True) -> Spans:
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
        Re-cast inconsistent rays from nudged origins (twice at most).

    Returns
    -------
    Spans
    """
    cfg = KernelConfig() if config is None else config
    if cfg.nearest:
        raise ValueError("spans need the chip's all-intersections mode, not nearest")
    patches, face_contains, band = _source_parts(source)
    o, d = check_rays(origins, directions)
    if bvh is None:
        bvh = build_bvh(patches.control_points)
    lo, hi = _solid_boxes(patches)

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
    cr_keep = ~np.isin(cr.ray, b_ray)
    s_keep = ~np.isin(s_ray, b_ray)
    parts = [(s_ray[s_keep], s_solid[s_keep], s_in[s_keep], s_out[s_keep])]
    detected = int(np.unique(b_ray).size)
    cparts = [Crossings(*(getattr(cr, f)[cr_keep] for f in Crossings.__dataclass_fields__))]
    nudge = np.zeros_like(o)
    repaired = 0
    if repair and b_ray.size:
        # Re-cast the broken rays from origins moved across the direction
        scale = tolerances.length_scale(patches.control_points)
        todo = np.unique(b_ray)
        for attempt in range(tolerances.REPAIR_ATTEMPTS):
            if todo.size == 0:
                break
            dd = d[todo]
            helper = np.where(np.abs(dd[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
            e1 = np.cross(dd, helper)
            e1 /= np.linalg.norm(e1, axis=1)[:, None]
            e2 = np.cross(dd, e1)
            ang = 2.399963229728653 * (attempt + 1)  # golden angle: a new side each try
            off = (np.cos(ang) * e1 + np.sin(ang) * e2) * (tolerances.NUDGE_REL * scale * (attempt + 1))
            o2 = o[todo] + off
            _, cr2, w2 = _cast(patches, face_contains, band, o2, dd, cfg, bvh, threads, refine, outside_fn(o2))
            r2, so2, i2, x2, br2, _, _ = w2
            good = np.setdiff1d(np.arange(todo.size), br2)
            sel = np.isin(r2, good)
            parts.append((todo[r2[sel]], so2[sel], i2[sel], x2[sel]))
            csel = np.isin(cr2.ray, good)
            cparts.append(Crossings(*((todo[getattr(cr2, f)[csel]] if f == "ray" else getattr(cr2, f)[csel])
                                      for f in Crossings.__dataclass_fields__)))
            nudge[todo[good]] = off[good]
            repaired += good.size
            todo = todo[np.unique(br2)] if br2.size else todo[:0]
        still = np.isin(b_ray, todo)
        b_ray, b_solid, b_code = b_ray[still], b_solid[still], b_code[still]
    ray = np.concatenate([p[0] for p in parts])
    solid = np.concatenate([p[1] for p in parts])
    t_in = np.concatenate([p[2] for p in parts])
    t_out = np.concatenate([p[3] for p in parts])
    order = np.lexsort((t_in, solid, ray))
    crs = Crossings(*(np.concatenate([getattr(c, f) for c in cparts]) for f in Crossings.__dataclass_fields__))
    corder = np.lexsort((crs.t, crs.solid, crs.ray))
    crs = Crossings(*(getattr(crs, f)[corder] for f in Crossings.__dataclass_fields__))
    reason = np.array([REASONS[c] for c in b_code], dtype=object)
    return Spans(ray=ray[order], solid=solid[order], t_enter=t_in[order], t_exit=t_out[order],
                 inconsistent=b_ray, inconsistent_solid=b_solid, reason=reason,
                 repaired=repaired, detected=detected, nudge=nudge, crossings=crs, n_rays=o.shape[0],
                 n_solids=patches.n_solids, hits=n_hits, reduced=n_reduced)
