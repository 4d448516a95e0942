"""Tests of solidray.cad_import: units, names, exact and fitted patches, trims, orientation,
bad input, and the real STEP files in ../shared/step (skipped where that folder is absent).

The checks are independent of the code under test where it matters: patches are evaluated
here with a plain Bernstein sum, on a denser sample grid than the fit measured itself;
OCCT (evaluation, solid classifier, ray/shape intersector) is the reference.
"""
from __future__ import annotations

import hashlib
import math
import re
import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from solidray import tolerances
from solidray.cad_import import CadImportError, Face, load_step, trim_arrays, \
    contains_kernel

from OCP.BRepAdaptor import BRepAdaptor_Surface
from OCP.BRepClass3d import BRepClass3d_SolidClassifier
from OCP.GeomAbs import GeomAbs_BSplineSurface
from OCP.IntCurvesFace import IntCurvesFace_ShapeIntersector
from OCP.TopAbs import TopAbs_IN, TopAbs_OUT
from OCP.gp import gp_Dir, gp_Lin, gp_Pnt

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
SHARED = ROOT.parent / "shared" / "step"
REF = json.loads((MODELS / "reference.json").read_text())
NAMES = sorted(REF["models"])
UNIT_WORDS = {"MM": "millimetre", "INCH": "inch", "M": "metre"}


@pytest.fixture(scope="module")
def models():
    return {n: load_step(MODELS / REF["models"][n]["file"]) for n in NAMES}


# --- independent patch evaluation -----------------------------------------------------

def bernstein(x):
    x = np.asarray(x, float)
    return np.stack([(1 - x) ** 3, 3 * x * (1 - x) ** 2, 3 * x ** 2 * (1 - x), x ** 3], -1)


def patch_points(cp, s, t):
    """cp (P,4,4,3), s (a,), t (b,) -> (P,a,b,3) by the Bernstein sum, term by term."""
    bs, bt = bernstein(s), bernstein(t)
    out = np.zeros((cp.shape[0], len(s), len(t), 3))
    for i in range(4):
        for j in range(4):
            out += bs[None, :, i, None, None] * bt[None, None, :, j, None] * cp[:, None, None, i, j]
    return out


def patch_derivs(cp, s, t):
    """dS/ds, dS/dt at paired (s, t) of single patches: cp (n,4,4,3), s,t (n,)."""
    s, t = np.asarray(s, float), np.asarray(t, float)
    bs, bt = bernstein(s), bernstein(t)
    ds = np.stack([-3 * (1 - s) ** 2, 3 * (1 - s) ** 2 - 6 * s * (1 - s),
                   6 * s * (1 - s) - 3 * s ** 2, 3 * s ** 2], -1)
    dt = np.stack([-3 * (1 - t) ** 2, 3 * (1 - t) ** 2 - 6 * t * (1 - t),
                   6 * t * (1 - t) - 3 * t ** 2, 3 * t ** 2], -1)
    p = np.einsum("ni,nj,nijk->nk", bs, bt, cp)
    return p, np.einsum("ni,nj,nijk->nk", ds, bt, cp), np.einsum("ni,nj,nijk->nk", bs, dt, cp)


DENSE = (np.arange(9) + 0.5) / 9  # 9 x 9 per patch, none on the fit's own 1/4 grid but 1/2


def dense_face_error(model, face):
    sl = face.patch_slice
    cp = model.patches.control_points[sl]
    pm = model.patches.param_map[sl]
    got = patch_points(cp, DENSE, DENSE)                                   # (P,9,9,3)
    u = pm[:, 0, None] + DENSE[None] * (pm[:, 1] - pm[:, 0])[:, None]      # (P,9)
    v = pm[:, 2, None] + DENSE[None] * (pm[:, 3] - pm[:, 2])[:, None]
    uu = np.broadcast_to(u[:, :, None], got.shape[:3]).reshape(-1)
    vv = np.broadcast_to(v[:, None, :], got.shape[:3]).reshape(-1)
    ref = model.surface_points(face.index, uu, vv).reshape(got.shape)
    return float(np.linalg.norm(got - ref, axis=-1).max())


# --- every model -------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_model_loads_with_units_solids_and_all_faces(models, name):
    m, ref = models[name], REF["models"][name]
    assert m.unit == "mm"
    assert m.file_unit == UNIT_WORDS[ref["file_unit"]]
    assert len(m.solids) == ref["n_solids"]
    assert m.warnings == []
    assert m.relative_tolerance == tolerances.FIT_TOLERANCE_REL
    for s in m.solids:
        assert s.tolerance == pytest.approx(tolerances.FIT_TOLERANCE_REL * s.length_scale)
        assert s.length_scale <= m.length_scale * (1 + 1e-12)
    assert m.tolerance == max(s.tolerance for s in m.solids)
    # well-made parts: faces meet their edges to round-off, or to the 1e-7 mm of OCCT's
    # approximated intersection curves (bspline_block's hole: 6.6e-8 mm, 1.2e-9 of it),
    # so the 'gaps' term stays far below the 1e-6 default tolerance
    assert max(f.edge_gap for f in m.faces) <= 1e-8 * m.length_scale
    assert "mm" in m.describe() and m.file_unit in m.describe()
    nface = 0
    for s in m.solids:
        for fi in s.face_indices:
            f = m.faces[fi]
            assert f.solid == s.index and f.patch_slice.stop > f.patch_slice.start
            assert np.all(m.patches.face[f.patch_slice] == f.index)
            assert np.all(m.patches.solid[f.patch_slice] == s.index)
            assert 0.0 <= f.fit_error <= m.tolerance
            for lp in f.loops:
                assert np.array_equal(lp[0], lp[-1])
            nface += 1
    assert nface == len(m.faces)
    # the patches cover the part: their hull's box matches the reference volume's scale
    lo = m.patches.control_points.reshape(-1, 3).min(0)
    hi = m.patches.control_points.reshape(-1, 3).max(0)
    assert np.prod(hi - lo) >= ref["total"]["occt"]["volume"] * (1 - 1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_fit_error_bound_holds_on_denser_samples(models, name):
    m = models[name]
    for f in m.faces:
        err = dense_face_error(m, f)
        assert err <= m.tolerance, (f.index, f.surface_type, err, m.tolerance)
        # the stored error is honest: the denser grid finds at most a little more (plus
        # float64 rounding of coordinates as large as the part's distance from the origin)
        rounding = 1e-12 * m.length_scale + 4e-15 * np.abs(m.patches.control_points).max()
        assert err <= 1.5 * f.fit_error + rounding, (f.index, err, f.fit_error)


def _bspline_degrees(m, f):
    ad = BRepAdaptor_Surface(m.occt_face(f.index))
    if ad.GetType() != GeomAbs_BSplineSurface:
        return None
    b = ad.BSpline()
    return b.UDegree(), b.VDegree(), b.IsURational() or b.IsVRational()


def test_exact_surfaces_stay_exact(models):
    seen = set()
    for name in ("box_with_holes", "bspline_block", "loft"):
        m = models[name]
        for f in m.faces:
            deg = _bspline_degrees(m, f)
            if f.surface_type == "plane":
                kind = "plane"
            elif deg is not None and not deg[2] and max(deg[:2]) <= 3:
                kind = f"bspline{max(deg[:2])}"
            else:
                continue
            assert f.exact, (name, f.index, kind)
            err = dense_face_error(m, f)
            assert err <= 1e-12 * m.length_scale, (name, f.index, kind, err)
            seen.add(kind)
    assert {"plane", "bspline2", "bspline3"} <= seen, seen


def test_non_exact_surfaces_are_fitted(models):
    types = {f.surface_type for m in models.values() for f in m.faces if not f.exact}
    assert {"cylinder", "cone", "sphere", "torus", "revolution", "bspline"} <= types
    # the rational NURBS sphere goes through the fit, not the exact path
    assert not models["nurbs_sphere"].faces[0].exact


def test_flatten_grid_splits_bowed_patches_exactly():
    """A long patch bowed along its length (a parabolic arch) is split along it, and only
    along it, into pieces that bow by at most FLATTEN_SAG_FRACTION of their shorter side;
    the pieces are the same surface (an independent Bernstein evaluation), meet bit for bit,
    keep the outer edges bit for bit, and a flat patch comes back unchanged."""
    from reference import evaluate
    from solidray.cad_import import FLATTEN_SAG_FRACTION, _curve_sag, flatten_grid
    s = np.linspace(0.0, 1.0, 4)
    P = np.zeros((4, 4, 3))
    P[..., 0] = s[:, None]                      # 1 wide along s
    P[..., 1] = 20.0 * s[None, :]               # 20 long along t
    P[..., 2] = np.array([0.0, 6.0, 6.0, 0.0])[None, :]   # bowed along t
    cp = P[None, None].copy()
    ug, vg = np.array([0.0, 2.0]), np.array([-1.0, 3.0])
    out, ug2, vg2 = flatten_grid(cp, ug, vg)
    nu, nv = out.shape[:2]
    assert nu == 1 and nv > 4
    assert np.array_equal(ug2, ug) and vg2[0] == vg[0] and vg2[-1] == vg[-1]
    side = np.minimum(np.linalg.norm(np.diff(out, axis=2), axis=-1).sum(axis=2).max(axis=2),
                      np.linalg.norm(np.diff(out, axis=3), axis=-1).sum(axis=3).max(axis=2))
    assert np.all(_curve_sag(out, 3) <= FLATTEN_SAG_FRACTION * side)
    assert np.all(_curve_sag(out, 2) <= FLATTEN_SAG_FRACTION * side)
    # the same surface: piece j covers t in [vg2[j], vg2[j+1]] of the face's v
    rng = np.random.default_rng(3)
    for j in range(nv):
        a, b = rng.uniform(0.0, 1.0, size=(2, 5))
        t = (vg2[j] + b * (vg2[j + 1] - vg2[j]) - vg[0]) / (vg[1] - vg[0])
        assert np.allclose(evaluate(out[0, j], a, b)[0], evaluate(P, a, t)[0], rtol=0, atol=1e-12)
    # seams bitwise, outer edges kept
    assert np.array_equal(out[0, 1:, :, 0], out[0, :-1, :, 3])
    assert np.array_equal(out[0, 0, :, 0], P[:, 0]) and np.array_equal(out[0, -1, :, 3], P[:, 3])
    flat = P.copy()
    flat[..., 2] = 0.0
    same = flatten_grid(flat[None, None], ug, vg)
    assert same[0].shape == (1, 1, 4, 4, 3) and np.array_equal(same[0][0, 0], flat)
    # a sliver column (a knot just inside the bound) that bows against its tiny width does
    # not make the whole face split: the grid of a flat 20 x 20 patch beside it stays 2 x 1
    wide = np.zeros((4, 4, 3))
    wide[..., 0] = 1.0 + 20.0 * s[:, None]
    wide[..., 1] = 20.0 * s[None, :]
    sliver = np.zeros((4, 4, 3))
    sliver[..., 0] = 1.0 - 1e-3 + 1e-3 * s[:, None]
    sliver[..., 1] = 20.0 * s[None, :]
    sliver[..., 2] = np.array([0.0, 0.01, 0.01, 0.0])[None, :]
    two = np.stack([sliver, wide])[:, None]
    got = flatten_grid(two, np.array([0.0, 0.001, 1.0]), np.array([0.0, 1.0]))
    assert got[0].shape[:2] == (2, 1)


def test_bowed_faces_are_split_and_straight_ones_are_not(models):
    """The vase's revolved profile (strips 1.4 x 21 mm bowing 3 mm along their length) is
    split along the profile; the cylinder's straight strips are left as the fit made them."""
    vase = {f.surface_type: f for f in models["vase"].faces}["revolution"]
    cyl = {f.surface_type: f for f in models["cylinder"].faces}["cylinder"]
    assert vase.grid[1] > 3 and cyl.grid[1] == 1


@pytest.mark.parametrize("name", NAMES)
def test_patch_grid_is_watertight(models, name):
    """Neighbouring patches share edges bit for bit; closed seams and poles close exactly."""
    m = models[name]
    for f in m.faces:
        nu, nv = f.grid
        cp = m.patches.control_points[f.patch_slice].reshape(nu, nv, 4, 4, 3)
        assert np.array_equal(cp[1:, :, 0], cp[:-1, :, 3])
        assert np.array_equal(cp[:, 1:, :, 0], cp[:, :-1, :, 3])
        gap = 1e-9 * m.length_scale
        if np.abs(cp[0, :, 0] - cp[-1, :, 3]).max() < gap:
            assert np.array_equal(cp[0, :, 0], cp[-1, :, 3])
        if np.abs(cp[:, 0, :, 0] - cp[:, -1, :, 3]).max() < gap:
            assert np.array_equal(cp[:, 0, :, 0], cp[:, -1, :, 3])
        for edge in (cp[:, 0, :, 0], cp[:, -1, :, 3], cp[0, :, 0], cp[-1, :, 3]):
            pts = edge.reshape(-1, 3)
            if np.abs(pts - pts[0]).max() < gap:
                assert np.all(pts == pts[0])


def test_poles_and_apex_are_collapsed(models):
    for name in ("sphere", "nurbs_sphere", "huge_sphere", "cone"):
        m = models[name]
        f = max(m.faces, key=lambda f: f.patch_slice.stop - f.patch_slice.start)
        nu, nv = f.grid
        cp = m.patches.control_points[f.patch_slice].reshape(nu, nv, 4, 4, 3)
        ends = [cp[:, 0, :, 0], cp[:, -1, :, 3], cp[0, :, 0], cp[-1, :, 3]]
        collapsed = [e for e in ends if np.all(e.reshape(-1, 3) == e.reshape(-1, 3)[0])]
        assert len(collapsed) == (1 if name == "cone" else 2), name


# --- orientation ---------------------------------------------------------------------

def _inside_points(m, f, k=5):
    """Patch points (of up to 6 patches) that lie on the trimmed face."""
    sl = np.arange(f.patch_slice.start, f.patch_slice.stop)
    pick = sl[np.linspace(0, len(sl) - 1, min(len(sl), 6)).astype(int)]
    k = k if len(sl) > 1 else 41  # one patch over a whole (maybe thin, holed) plane face
    g = (np.arange(k) + 0.5) / k
    pid = np.repeat(pick, k * k)
    s = np.tile(np.repeat(g, k), len(pick))
    t = np.tile(np.tile(g, k), len(pick))
    u, v = m.patch_uv(pid, s, t)
    ok = np.nonzero(m.face_contains(np.full(len(pid), f.index), u, v, band=0.0))[0]
    ok = ok[np.linspace(0, len(ok) - 1, min(len(ok), 10)).astype(int)] if len(ok) else ok
    return pid[ok], s[ok], t[ok]


@pytest.mark.parametrize("name", NAMES)
def test_outward_normal_on_every_face(models, name):
    m = models[name]
    states = {}
    for f in m.faces:
        pid, s, t = _inside_points(m, f)
        assert len(pid) > 0, (f.index, f.surface_type)
        p, ds, dt = patch_derivs(m.patches.control_points[pid], s, t)
        n = m.patches.sign[pid, None] * np.cross(ds, dt)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        step = 1e-4 * m.length_scale
        cls = BRepClass3d_SolidClassifier(m.occt_solid(f.solid))
        votes = []
        for q, nn in zip(p, n):
            cls.Perform(gp_Pnt(*(q + step * nn)), m.tolerance)
            out_state = cls.State()
            cls.Perform(gp_Pnt(*(q - step * nn)), m.tolerance)
            votes.append(out_state == TopAbs_OUT and cls.State() == TopAbs_IN)
        assert np.mean(votes) >= 0.8 and sum(votes) >= 1, (f.index, f.surface_type, votes)
        states[f.reversed] = True
    if name in ("box_with_holes", "shelled_box", "plate_many_holes"):
        assert set(states) == {True, False}  # mixed FORWARD / REVERSED faces


# --- trimming ------------------------------------------------------------------------

def _square_face(loops):
    return Face(0, 0, "plane", False, np.array([0, 10, 0, 10.0]), loops, 0.0, True,
                slice(0, 1), (1, 1), np.array([1.0, 1.0]))


def test_face_contains_kernel_on_a_plate_with_holes():
    outer = np.array([[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]], float)
    a = np.linspace(0, 2 * np.pi, 400)
    hole1 = np.c_[3 + np.cos(a), 3 + np.sin(a)]
    hole2 = np.c_[7 + 1.5 * np.cos(a[::-1]), 6 + 1.5 * np.sin(a[::-1])]
    arrs = trim_arrays([_square_face([outer, hole1, hole2])])
    u = np.array([5.0, 3.0, 7.0, 3.0, 11.0, -0.0005, 10.0, 3.0 + 0.9995, 0.5])
    v = np.array([5.0, 3.0, 6.0, 4.5, 5.0, 5.0, 10.0, 3.0, 9.5])
    want_no_band = [True, False, False, True, False, False, None, False, True]
    want_band = [True, False, False, True, False, True, True, True, True]
    for band, want in ((0.0, want_no_band), (0.001, want_band)):
        out = np.empty(len(u), bool)
        contains_kernel(np.zeros(len(u), np.int64), u, v, *arrs[:5],
                        np.full((1, 2), band), out)
        for got, w in zip(out, want):
            assert w is None or got == w, (band, out, want)
    out = np.empty(2, bool)
    contains_kernel(np.array([-1, 5]), np.zeros(2), np.zeros(2), *arrs[:5],
                    np.zeros((1, 2)), out)
    assert out.tolist() == [True, False]  # untrimmed patch; unknown face


def _ray_patch_hits(cp, o, d):
    """All (patch, s, t, ray parameter) where the ray o + l d meets the patches: Newton
    from a 4 x 4 start grid on every patch whose box the ray touches."""
    lo, hi = cp.reshape(len(cp), -1, 3).min(1), cp.reshape(len(cp), -1, 3).max(1)
    pad = 1e-9 * np.abs(cp).max() + 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - pad - o) / d
        t2 = (hi + pad - o) / d
    tmin = np.nanmax(np.where(np.isfinite(t1), np.minimum(t1, t2), -np.inf), axis=1)
    tmax = np.nanmin(np.where(np.isfinite(t1), np.maximum(t1, t2), np.inf), axis=1)
    par = (d == 0)
    inside_par = np.all(~par | ((o >= lo - pad) & (o <= hi + pad)), axis=1)
    cand = np.nonzero((tmin <= tmax) & inside_par)[0]
    g = (np.arange(4) + 0.5) / 4
    hits = []
    for p in cand:
        s = np.repeat(g, 4)
        t = np.tile(g, 4)
        lam = np.zeros(16)
        c = np.repeat(cp[p][None], 16, axis=0)
        for _ in range(30):
            pt, ds, dt = patch_derivs(c, s, t)
            r = pt - (o + lam[:, None] * d)
            jac = np.stack([ds, dt, -np.broadcast_to(d, ds.shape)], axis=-1)
            ok = np.abs(np.linalg.det(jac)) > 1e-300
            step = np.zeros((16, 3))
            step[ok] = np.linalg.solve(jac[ok], r[ok][..., None])[..., 0]
            s, t, lam = np.clip(s - step[:, 0], -0.5, 1.5), np.clip(t - step[:, 1], -0.5, 1.5), \
                lam - step[:, 2]
        pt, _, _ = patch_derivs(c, s, t)
        res = np.linalg.norm(pt - (o + lam[:, None] * d), axis=1)
        good = (res < 1e-9 * (1 + np.abs(cp).max())) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
        for k in np.nonzero(good)[0]:
            hits.append((p, s[k], t[k], lam[k]))
    return hits


def _valid_hits(m, o, d):
    """Distinct ray parameters of hits that the trims keep."""
    hits = _ray_patch_hits(m.patches.control_points, o, d)
    if not hits:
        return []
    pid = np.array([h[0] for h in hits])
    u, v = m.patch_uv(pid, [h[1] for h in hits], [h[2] for h in hits])
    keep = m.face_contains(m.patches.face[pid], u, v)
    lams = sorted(h[3] for h, k in zip(hits, keep) if k)
    out = []
    for x in lams:  # merge the same crossing found on neighbouring patches / faces
        if not out or x - out[-1] > 1e-7 * m.length_scale:
            out.append(x)
    return out


def _occt_hits(m, o, d):
    inter = IntCurvesFace_ShapeIntersector()
    inter.Load(m.occt_solid(0), m.tolerance)
    inter.Perform(gp_Lin(gp_Pnt(*o), gp_Dir(*d)), -1e30, 1e30)
    w = sorted(inter.WParameter(i) for i in range(1, inter.NbPnt() + 1))
    out = []
    for x in w:
        if not out or x - out[-1] > 1e-7 * m.length_scale:
            out.append(x)
    return out


def test_ray_through_a_hole_misses_the_plate(models):
    m = models["box_with_holes"]
    down = np.array([0.0, 0.0, -1.0])
    # through hole centres (x, y) = (-18, 0), (0, 8), (20, -6): nothing is hit
    for x, y in ((-18.0, 0.0), (0.0, 8.0), (20.0, -6.0), (-18.0 + 3.9, 0.0)):
        assert _valid_hits(m, np.array([x, y, 50.0]), down) == [], (x, y)
    # through material: top and bottom plate
    for x, y in ((-25.0, 10.0), (10.0, 0.0), (-18.0 + 4.1, 0.0)):
        hits = _valid_hits(m, np.array([x, y, 50.0]), down)
        assert np.allclose(hits, [40.0, 60.0], atol=1e-6), (x, y, hits)


@pytest.mark.parametrize("name", ["box_with_holes", "plate_many_holes", "bspline_block",
                                  "filleted_bracket", "vase", "torus"])
def test_trimmed_hits_match_occt_on_generic_rays(models, name):
    m = models[name]
    rng = np.random.default_rng(7)
    lo = m.patches.control_points.reshape(-1, 3).min(0)
    hi = m.patches.control_points.reshape(-1, 3).max(0)
    centre, size = (lo + hi) / 2, (hi - lo)
    checked = 0
    for _ in range(12):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        target = centre + (rng.random(3) - 0.5) * size * 0.8
        o = target - d * 2 * np.linalg.norm(size)
        want = _occt_hits(m, o, d)
        got = _valid_hits(m, o, d)
        assert len(got) == len(want), (name, o, d, got, want)
        assert np.allclose(got, want, atol=1e-5 * m.length_scale)
        checked += len(want)
    assert checked > 0


# --- bad input -----------------------------------------------------------------------

def _digest(p):
    return hashlib.sha256(Path(p).read_bytes()).hexdigest(), os.stat(p).st_mtime_ns


@pytest.mark.parametrize("fname, words", [
    ("not_step.step", "not a STEP file"),
    ("truncated.step", "truncated"),
    ("surfaces_only.step", "no closed solid"),
    ("open_shell.step", "open shell"),
])
def test_bad_inputs_raise_one_line_errors(fname, words):
    path = MODELS / "bad" / fname
    before = _digest(path)
    with pytest.raises(CadImportError) as exc:
        load_step(path)
    msg = str(exc.value)
    assert str(path) in msg and words in msg and "\n" not in msg
    assert isinstance(exc.value, ValueError)
    assert _digest(path) == before  # the user's file is never modified


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(CadImportError, match="file not found"):
        load_step(tmp_path / "nope.step")
    with pytest.raises(CadImportError, match="directory"):
        load_step(tmp_path)


def test_not_a_regular_file_is_refused(tmp_path):
    # (a helper's hunt, session 13: /dev/zero read without end, a FIFO blocked on open)
    fifo = tmp_path / "fifo.step"
    os.mkfifo(fifo)
    for p in (fifo, "/dev/zero"):
        with pytest.raises(CadImportError, match="not a regular file"):
            load_step(p)


def test_garbage_between_header_and_trailer(tmp_path):
    p = tmp_path / "garbage.step"
    p.write_text("ISO-10303-21;\nHEADER;\nthis is ( not ; STEP\nENDSEC;\nEND-ISO-10303-21;\n")
    with pytest.raises(CadImportError) as exc:
        load_step(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_closed_shell_is_treated_as_a_solid():
    m = load_step(MODELS / "bad" / "closed_shell.step")
    assert len(m.solids) == 1
    assert "closed shell treated as a solid" in m.solids[0].note
    # its normals point out of the 10 mm cube
    c = m.patches.control_points
    p, ds, dt = patch_derivs(c, np.full(len(c), 0.5), np.full(len(c), 0.5))
    n = m.patches.sign[:, None] * np.cross(ds, dt)
    assert np.all(np.einsum("ij,ij->i", n, p) > 0)


def test_free_face_next_to_a_solid_is_skipped_with_a_warning():
    m = load_step(MODELS / "bad" / "solid_and_free_face.step")
    assert len(m.solids) == 1 and len(m.faces) == 6
    assert len(m.warnings) == 1 and "free surfaces" in m.warnings[0]


# --- options and helpers -------------------------------------------------------------

def test_tolerance_argument_drives_the_fit():
    coarse = load_step(MODELS / "torus.step", tolerance=1e-2)
    fine = load_step(MODELS / "torus.step", relative_tolerance=1e-8)
    assert coarse.tolerance == 1e-2 and coarse.fit_error <= 1e-2
    assert fine.tolerance == pytest.approx(1e-8 * fine.length_scale)
    assert len(coarse.patches) < len(fine.patches)
    for m in (coarse, fine):
        assert dense_face_error(m, m.faces[0]) <= m.tolerance


def test_nested_length_unit_is_refused(tmp_path):
    # A FOOT defined as 12 INCH, the INCH as 25.4 mm: legal STEP, but OCCT's reader
    # resolves one level and reads it at the wrong scale (a helper's hunt: 1 ft as 1 mm,
    # reported as "file unit foot", 2.8e7x the volume off).  load_step refuses it.
    import re
    import cadquery as cq
    text = (MODELS / "shelled_box.step").read_text()          # written in inches
    inch = re.search(r"#308 = (\( CONVERSION_BASED_UNIT\('INCH',#310\)[^;]*);", text)
    assert inch is not None
    end = text.index("ENDSEC;", text.index("DATA;"))
    foot = (text[:end] + f"#993 = {inch.group(1)};\n"
            "#990 = LENGTH_MEASURE_WITH_UNIT(LENGTH_MEASURE(12.),#993);\n" + text[end:])
    foot = foot.replace("#308 = ( CONVERSION_BASED_UNIT('INCH',#310)",
                        "#308 = ( CONVERSION_BASED_UNIT('FOOT',#990)")
    path = tmp_path / "foot_of_inches.step"
    path.write_text(foot)
    # (OCCT's own reading: not 12**3 times the inch file's volume; if a later OCCT gets
    # this right, the refusal can go)
    v_inch = cq.importers.importStep(str(MODELS / "shelled_box.step")).val().Volume()
    v_foot = cq.importers.importStep(str(path)).val().Volume()
    assert not math.isclose(v_foot, 12 ** 3 * v_inch, rel_tol=1e-6)
    with pytest.raises(CadImportError, match="'FOOT' is defined through another "
                                             "conversion-based unit \\('INCH'\\)"):
        load_step(path)


def _inch_unit(text, unit_id, new=9001):
    """``text`` with the SI millimetre length unit entity ``#unit_id`` turned into an INCH
    (defined through new entities ``#new`` to ``#new + 2``)."""
    old = f"#{unit_id} = ( LENGTH_UNIT() NAMED_UNIT(*) SI_UNIT(.MILLI.,.METRE.) );"
    assert old in text
    return text.replace(old, (
        f"#{unit_id} = ( CONVERSION_BASED_UNIT('INCH',#{new + 1}) LENGTH_UNIT() "
        f"NAMED_UNIT(#{new + 2}) );\n"
        f"#{new} = ( LENGTH_UNIT() NAMED_UNIT(*) SI_UNIT(.MILLI.,.METRE.) );\n"
        f"#{new + 1} = LENGTH_MEASURE_WITH_UNIT(LENGTH_MEASURE(25.4),#{new});\n"
        f"#{new + 2} = DIMENSIONAL_EXPONENTS(1.,0.,0.,0.,0.,0.,0.);"))


def test_file_unit_is_the_solids_not_the_assemblys(tmp_path):
    # An Autodesk Inventor assembly (a DIN 933 screw, found in session 20's sweep) puts its
    # placement in an inch context and the part's B-rep in a millimetre one: OCCT names
    # the first context's unit, and the file was reported as "inch".  assembly_two's
    # assembly context (#24) turned into inches: the placements scale, the parts do not
    path = tmp_path / "inch_assembly.step"
    path.write_text(_inch_unit((MODELS / "assembly_two.step").read_text(), 24))
    m, ref = load_step(path), load_step(MODELS / "assembly_two.step")
    assert m.file_unit == "millimetre" and not any("unit" in w for w in m.warnings)
    lo = m.patches.control_points.reshape(-1, 3).min(axis=0)
    lo_ref = ref.patches.control_points.reshape(-1, 3).min(axis=0)
    assert lo[0] == pytest.approx(25.4 * lo_ref[0]) and lo_ref[0] > 0
    for s, t in zip(m.solids, ref.solids):
        ext = np.ptp(m.patches.control_points[m.patches.solid == s.index].reshape(-1, 3), 0)
        ext_ref = np.ptp(ref.patches.control_points[ref.patches.solid == t.index]
                         .reshape(-1, 3), 0)
        assert np.allclose(ext, ext_ref, rtol=1e-12)
    # Its second part's context (#485) in inches too: two units, named and warned about
    path2 = tmp_path / "mixed_parts.step"
    path2.write_text(_inch_unit(path.read_text(), 485, 9011))
    m2 = load_step(path2)
    assert m2.file_unit == "millimetre, inch"
    assert any("several length units (millimetre, inch)" in w for w in m2.warnings)


def test_unit_named_against_its_factor_is_labelled_by_the_factor(tmp_path):
    # An INCH defined as 10 mm (a helper's hunt): OCCT applies the file's factor, so the
    # lengths are right as the file defines them, but the unit was reported as "inch"
    text = (MODELS / "shelled_box.step").read_text()          # written in inches
    assert "#310 = LENGTH_MEASURE_WITH_UNIT(25.4,#311);" in text
    path = tmp_path / "ten_mm_inch.step"
    path.write_text(text.replace("#310 = LENGTH_MEASURE_WITH_UNIT(25.4,#311);",
                                 "#310 = LENGTH_MEASURE_WITH_UNIT(LENGTH_MEASURE(10.),#311);"))
    m, ref = load_step(path), load_step(MODELS / "shelled_box.step")
    assert ref.file_unit == "inch" and not any("defined as" in w for w in ref.warnings)
    assert m.file_unit == "inch (10 mm)"
    assert any("'INCH' is defined as 10 mm, not 25.4 mm" in w for w in m.warnings)
    assert m.length_scale == pytest.approx(ref.length_scale * 10 / 25.4, rel=1e-9)


def _instanced_twice(path, operator=None):
    """An asymmetric part placed twice in an XCAF assembly, the second 60 mm along x;
    with ``operator`` (origin, axis1, axis2, axis3, scale) STEP text, the second
    placement's ITEM_DEFINED_TRANSFORMATION is replaced by a
    CARTESIAN_TRANSFORMATION_OPERATOR_3D with those fields (as a helper's hunt wrote it)."""
    import re
    import cadquery as cq
    from OCP.STEPCAFControl import STEPCAFControl_Writer
    from OCP.STEPControl import STEPControl_AsIs
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDocStd import TDocStd_Document
    from OCP.TopLoc import TopLoc_Location
    from OCP.XCAFDoc import XCAFDoc_DocumentTool
    from OCP.gp import gp_Trsf, gp_Vec
    part = (cq.Workplane("XY").box(20, 10, 5).faces(">Z").workplane().center(5, 2)
            .circle(2).extrude(6)).val().wrapped
    doc = TDocStd_Document(TCollection_ExtendedString("XmlOcaf"))
    st = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    asm = st.NewShape()
    label = st.AddShape(part, False)
    st.AddComponent(asm, label, TopLoc_Location(gp_Trsf()))
    t = gp_Trsf()
    t.SetTranslation(gp_Vec(60, 0, 0))
    st.AddComponent(asm, label, TopLoc_Location(t))
    st.UpdateAssemblies()
    w = STEPCAFControl_Writer()
    w.Transfer(doc, STEPControl_AsIs)
    w.Write(str(path))
    if operator is not None:
        s = path.read_text()
        last = re.findall(r"(#\d+) = ITEM_DEFINED_TRANSFORMATION\('',''(,#\d+,#\d+)\);", s)[-1]
        o, a1, a2, a3, sc = operator
        s = s.replace(
            f"{last[0]} = ITEM_DEFINED_TRANSFORMATION('',''{last[1]});",
            f"{last[0]} = CARTESIAN_TRANSFORMATION_OPERATOR_3D('','','',#901,#902,#900,{sc},"
            f"#903);\n#900 = CARTESIAN_POINT('',{o});\n#901 = DIRECTION('',{a1});\n"
            f"#902 = DIRECTION('',{a2});\n#903 = DIRECTION('',{a3});")
        path.write_text(s)
    return path


@pytest.mark.parametrize("axes, scale, refused", [
    (("(1.,0.,0.)", "(0.,1.,0.)", "(0.,0.,1.)"), "1.", None),
    (("(0.,1.,0.)", "(-1.,0.,0.)", "(0.,0.,1.)"), "1.", None),          # a rotation
    (("(1.,0.,0.)", "(0.,-1.,0.)", "(0.,0.,1.)"), "1.", "mirrors"),
    (("(-1.,0.,0.)", "(0.,-1.,0.)", "(0.,0.,-1.)"), "1.", "mirrors"),   # point inversion
    (("(1.,0.,0.)", "(0.,1.,0.)", "(0.,0.,1.)"), "2.", "scales by 2"),
    (("(1.,0.,0.)", "(0.,1.,0.)", "(0.,0.,1.)"), "$", None),            # scale omitted: 1
])
def test_non_rigid_placement_is_refused(tmp_path, axes, scale, refused):
    # A mirror or a scale placing an assembly instance (CARTESIAN_TRANSFORMATION_OPERATOR_3D,
    # legal STEP): OCCT's reader takes a mirror for a rotation and drops a scale (a helper's
    # hunt, session 12: a scale of 2 read as 1, 8x the volume off, OCCT's own values
    # agreeing), so such a file is refused; a rotation or the identity loads
    import cadquery as cq
    path = _instanced_twice(tmp_path / "placed.step", ("(60.,0.,0.)",) + axes + (scale,))
    if refused is None:
        m = load_step(path)
        assert len(m.solids) == 2
        # the second instance is the first moved rigidly: the same box sides, in some order
        ext = [np.sort(np.ptp(m.solid_model(i).patches.control_points.reshape(-1, 3), axis=0))
               for i in range(2)]
        assert np.allclose(ext[0], ext[1], rtol=1e-9)
        return
    # (OCCT's own reading: both instances the same volume, so the scale or mirror is lost;
    # if a later OCCT applies it, the refusal can go)
    vols = [s.Volume() for s in cq.importers.importStep(str(path)).solids().vals()]
    assert len(vols) == 2 and vols[0] == pytest.approx(vols[1], rel=1e-9)
    with pytest.raises(CadImportError, match=f"CARTESIAN_TRANSFORMATION_OPERATOR_3D #\\d+ "
                                             f"{refused}"):
        load_step(path)


def test_fit_takes_what_the_patch_limit_allows(monkeypatch):
    # A fit whose next refinement would pass the limit takes the largest part of it that
    # fits, instead of stopping (a helper's hunt: a NURBS face with weights 1/30..30 gave
    # up at 64 x 64 of 65536 patches, 1.4e-3 mm off; it now converges at 1e-6)
    import solidray.cad_import as ci
    monkeypatch.setattr(ci, "MAX_PATCHES_PER_FACE", 200)
    m = ci.load_step(MODELS / "torus.step", relative_tolerance=1e-10)
    (face,) = m.faces
    n = face.grid[0] * face.grid[1]
    assert 150 <= n <= 200
    # (before: it stopped at 18 x 9 = 162 patches, 1.8e-2 mm off; now 14 x 14, 3.1e-3)
    assert face.fit_error < 5e-3
    assert any(f"with {n} patches" in w and "limit of 200" in w for w in m.warnings)


def test_each_solid_is_fitted_relative_to_its_own_size(tmp_path):
    # Two 10 mm cylinders 5000 mm apart in one assembly: each is fitted to the relative
    # tolerance of its own diagonal, not of the assembly's (which made the far one's fit
    # 300x coarser, relative to itself, than the same part alone)
    from solids import write_far_pair
    path = write_far_pair(tmp_path / "far_pair.step")
    m = load_step(path, relative_tolerance=1e-7)
    # one product used twice: each solid is named by its instance (NAUO) name
    assert [(s.name, s.path) for s in m.solids] == [("near", "pair/near"), ("far", "pair/far")]
    assert m.length_scale > 5000
    for s in m.solids:
        assert s.length_scale == pytest.approx(math.sqrt(10 ** 2 + 10 ** 2 + 10 ** 2), rel=1e-3)
        assert s.tolerance == pytest.approx(1e-7 * s.length_scale)
        one = m.solid_model(s.index)
        assert one.tolerance == s.tolerance and one.length_scale == s.length_scale
        assert max(f.fit_error for f in one.faces) <= s.tolerance
    near, far = (m.solid_model(i) for i in range(2))
    assert len(near.patches) == len(far.patches)
    assert "of each solid's diagonal" in m.describe()
    # an absolute tolerance is every solid's
    coarse = load_step(path, tolerance=1e-3)
    assert coarse.relative_tolerance is None
    assert [s.tolerance for s in coarse.solids] == [1e-3, 1e-3]


def test_solid_model_and_pickle(models):
    m = models["assembly_two"]
    assert [s.name for s in m.solids] == ["base", "post"]
    assert [s.path for s in m.solids] == ["pair/base", "pair/post"]
    one = m.solid_model(1)
    assert len(one.solids) == 1 and one.solids[0].name == "post"
    assert len(one.faces) == len(m.solids[1].face_indices)
    assert np.all(one.patches.solid == 0)
    assert set(np.unique(one.patches.face)) == set(range(len(one.faces)))
    f = one.faces[0]
    u, v = one.patch_uv([f.patch_slice.start], [0.5], [0.5])
    assert one.face_contains([0], u, v).shape == (1,)
    back = pickle.loads(pickle.dumps(m))
    assert np.array_equal(back.patches.control_points, m.patches.control_points)
    uv = m.patch_uv(range(5), [0.5] * 5, [0.5] * 5)
    assert np.array_equal(back.face_contains(m.patches.face[:5], *uv),
                          m.face_contains(m.patches.face[:5], *uv))


def test_occt_reference_reports_its_own_spread():
    """For a freeform solid OCCT's two integrators run and their difference is reported:
    on the vase (a surface of revolution about z) the adaptive one breaks the symmetry
    (Ixx - Iyy = 2.7e-4 Ixx) that the plain one keeps; an analytic solid has none."""
    from solidray.cad_import import occt_mass_properties
    o = occt_mass_properties(load_step(MODELS / "vase.step"), 0)
    assert o["spread"]["inertia"] > 1e-5 and o["spread"]["volume"] < 1e-9
    I = o["inertia"]
    assert abs(I[0, 0] - I[1, 1]) > 1e-5 * I[0, 0]   # the adaptive value, as returned
    c = occt_mass_properties(load_step(MODELS / "cylinder.step"), 0)
    assert set(c["spread"]) == {"volume", "center_of_mass", "inertia"}
    assert all(v <= tolerances.REFERENCE_SPREAD_SHOWN for v in c["spread"].values())
    assert "Gauss" in c["method"]


def test_occt_reference_on_analytic_faces_with_spline_edges(tmp_path):
    """Planes and cylinders bounded by B-spline edges (a cylinder with a cross hole, as in
    a Fusion 360 body of a helper's sweep): OCCT's plain Gauss variant is not exact there
    (2.9e-5 off in volume), so the reference is the adaptive one, checked against the
    closed form, and the two variants' spread is reported."""
    import cadquery as cq
    from scipy.integrate import quad
    from solidray.cad_import import occt_mass_properties
    R, h, r, zc = 10.0, 20.0, 5.0, 10.0
    body = cq.Workplane("XY").circle(R).extrude(h)
    hole = cq.Workplane("YZ").workplane(offset=-15).center(0, zc).circle(r).extrude(30)
    path = tmp_path / "cross_hole.step"
    cq.exporters.export(body.cut(hole), str(path))
    # the hole takes, at each height y across it, a chord 2 sqrt(r^2 - y^2) of the
    # bore times the body's width 2 sqrt(R^2 - y^2)
    cut, _ = quad(lambda y: 4.0 * math.sqrt(R * R - y * y) * math.sqrt(r * r - y * y),
                  -r, r, epsabs=0.0, epsrel=1e-13)
    exact = math.pi * R * R * h - cut
    o = occt_mass_properties(load_step(path), 0)
    assert "Eps" in o["method"].split(";")[0]
    assert abs(o["volume"] - exact) <= 1e-9 * exact
    assert o["spread"]["volume"] > 1e-6


def test_reference_values_are_consistent():
    for name, e in REF["models"].items():
        assert (MODELS / e["file"]).stat().st_size < 100_000
        for entry in e["solids"] + [e["total"]]:
            o = entry["occt"]
            assert ("VolumeProperties_s" in o["method"]
                    or o["method"].startswith("divergence theorem")) and o["volume"] > 0
            if "analytic" in entry:
                a = entry["analytic"]
                assert o["volume"] == pytest.approx(a["volume"], rel=1e-8), name
                scale = np.abs(a["inertia_com"]).max()
                assert np.allclose(o["inertia_com"], a["inertia_com"], rtol=0, atol=1e-6 * scale)
                size = a["volume"] ** (1 / 3)
                assert np.allclose(o["centre_of_mass"], a["centre_of_mass"], rtol=0,
                                   atol=1e-9 * size + 1e-12 * np.abs(a["centre_of_mass"]).max())


# --- real STEP files -----------------------------------------------------------------

shared = pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/step is not here")


def _extent(m):
    p = m.patches.control_points.reshape(-1, 3)
    return p.max(0) - p.min(0)


@shared
def test_shared_inch_file():
    m = load_step(SHARED / "trimesh_base_interface_ap203_sw2018_inch.STEP")
    assert m.file_unit == "inch" and m.unit == "mm"
    assert [s.name for s in m.solids] == ["base_interface_AP203"]
    assert len(m.faces) == 30 and m.warnings == []
    assert np.allclose(np.sort(_extent(m)), [4.7625, 599.41, 638.67], rtol=1e-3)


@shared
def test_shared_metre_file():
    m = load_step(SHARED / "foxtrot_cube_hole_onshape.step")
    assert m.file_unit == "metre"
    assert len(m.solids) == 1 and m.solids[0].name == "Part 1" and len(m.faces) == 7
    assert np.allclose(_extent(m), [50.8, 25.4, 25.4], rtol=1e-9)


@shared
def test_shared_nested_assembly():
    m = load_step(SHARED / "cadquery_nested_assembly_4boxes.step")
    assert m.file_unit == "millimetre" and len(m.solids) == 4
    assert [s.name for s in m.solids] == ["TOP_part", "SECOND_part", "BOTTOM_part",
                                          "BOTTOM_part"]
    assert m.solids[0].path == "CQ assembly/TOP/TOP_part"
    assert m.solids[2].path.startswith("CQ assembly/TOP/SECOND/BOTTOM/BOTTOM_part")
    assert len({s.path for s in m.solids}) == 4
    # nested placements applied: the four boxes sit in different places
    centres = [m.patches.control_points[m.patches.solid == k].reshape(-1, 3).mean(0)
               for k in range(4)]
    assert min(np.linalg.norm(a - b) for i, a in enumerate(centres) for b in centres[i + 1:]) > 0.5


@shared
def test_shared_freeform_screw():
    m = load_step(SHARED / "build123d_M6x12_countersunk_screw.step")
    assert m.file_unit == "millimetre" and len(m.solids) == 1 and len(m.faces) == 28
    types = [f.surface_type for f in m.faces]
    assert types.count("revolution") == 2 and types.count("bspline") == 6
    assert types.count("cone") == 2 and types.count("cylinder") == 10
    for f in m.faces:
        assert dense_face_error(m, f) <= m.tolerance


def _box_with_a_wireframe(tmp_path, body_name=""):
    """A 10 mm box whose product 'bracket' holds, besides the B-rep, a wireframe
    representation (one polyline), as a Siemens NX 9 part with construction geometry
    does: OCCT's reader makes the product an assembly of an unnamed solid and an unnamed
    compound."""
    import cadquery as cq
    path = tmp_path / "box.step"
    cq.exporters.export(cq.Workplane().box(10, 10, 10), str(path))
    t = path.read_text()
    sdr = re.search(r"#(\d+) = SHAPE_DEFINITION_REPRESENTATION\(#(\d+),#(\d+)\);", t)
    brep = re.search(rf"#{sdr.group(3)} = ADVANCED_BREP_SHAPE_REPRESENTATION\('',"
                     r"\(#(\d+),#(\d+)\),#(\d+)\);", t)
    axis, solid, ctx = brep.groups()
    t = t.replace(sdr.group(0), f"#{sdr.group(1)} = SHAPE_DEFINITION_REPRESENTATION("
                                f"#{sdr.group(2)},#9000);")
    t = t.replace(f"#{solid} = MANIFOLD_SOLID_BREP('',", f"#{solid} = MANIFOLD_SOLID_BREP("
                                                       f"'{body_name}',")
    t = re.sub(r"PRODUCT\('[^']*',\s*'[^']*'", "PRODUCT('bracket','bracket'", t)
    extra = (f"#9000 = SHAPE_REPRESENTATION('',(#{axis}),#{ctx});\n"
             f"#9001 = SHAPE_REPRESENTATION_RELATIONSHIP('','',#9000,#{sdr.group(3)});\n"
             f"#9002 = GEOMETRICALLY_BOUNDED_WIREFRAME_SHAPE_REPRESENTATION('',(#9003),"
             f"#{ctx});\n"
             "#9003 = GEOMETRIC_CURVE_SET('',(#9004));\n"
             "#9004 = POLYLINE('',(#9005,#9006));\n"
             "#9005 = CARTESIAN_POINT('',(0.,0.,20.));\n"
             "#9006 = CARTESIAN_POINT('',(10.,0.,20.));\n"
             "#9007 = SHAPE_REPRESENTATION_RELATIONSHIP('','',#9000,#9002);\n")
    out = tmp_path / f"bracket{body_name}.step"
    out.write_text(t.replace("ENDSEC;\nEND-ISO", extra + "ENDSEC;\nEND-ISO"))
    return out


def test_occt_placeholder_names_give_way_to_the_product(tmp_path):
    # (session 21's sweep: a Siemens NX 9 part with construction geometry was named
    # 'SOLID', OCCT's name for the unnamed solid it makes a component of the product)
    m = load_step(_box_with_a_wireframe(tmp_path))
    assert [(s.name, s.path) for s in m.solids] == [("bracket", "bracket")]
    # ...also after a cadquery assembly export, which turns off XCAF's naming of unnamed
    # shapes for the whole process (a reviewer found the name then 'unnamed')
    import cadquery as cq
    from OCP.XCAFDoc import XCAFDoc_ShapeTool
    cq.Assembly(cq.Workplane().box(1, 1, 1), name="a").export(str(tmp_path / "a.step"))
    before = XCAFDoc_ShapeTool.AutoNaming_s()
    m = load_step(_box_with_a_wireframe(tmp_path))
    assert [(s.name, s.path) for s in m.solids] == [("bracket", "bracket")]
    assert XCAFDoc_ShapeTool.AutoNaming_s() == before     # restored as it was
    # a body the file itself calls 'SOLID' keeps its name
    m = load_step(_box_with_a_wireframe(tmp_path, "SOLID"))
    assert [s.name for s in m.solids] == ["SOLID"]


def test_empty_shell_is_refused_as_empty(tmp_path):
    # (session 21's sweep: a shell whose faces OCCT could not read, invalid FACE entities
    # in a hand-written FACETED_BREP, was called "an open shell of 0 face(s) (free
    # surfaces, not a solid)")
    import cadquery as cq
    box = tmp_path / "box.step"
    cq.exporters.export(cq.Workplane().box(1, 1, 1), str(box))
    text = re.sub(r"CLOSED_SHELL\('',\(#[^)]*\)\)", "CLOSED_SHELL('',())", box.read_text())
    path = tmp_path / "empty_shell.step"
    path.write_text(text)
    with pytest.raises(CadImportError, match=r"no closed solid in the file \(.*skipped an "
                                             r"empty shell \(no face the reader could make"):
        load_step(path)


def test_entities_keep_a_semicolon_inside_a_string():
    # (a reviewer: a ';' in a name cut the entity there, and the solids' context, a
    # placement operator or a nested unit behind it went unseen)
    from solidray.cad_import import _entities
    text = (b"#1 = ADVANCED_BREP_SHAPE_REPRESENTATION('a;b (it''s; here)',(#2,#3),#4);\n"
            b"#2=CARTESIAN_POINT('',(1.,2.,3.));")
    ents = _entities(text)
    assert ents[1] == b" ADVANCED_BREP_SHAPE_REPRESENTATION('a;b (it''s; here)',(#2,#3),#4)"
    assert ents[2] == b"CARTESIAN_POINT('',(1.,2.,3.))"
    # A stray quote (a careless writer's "Bob's part") must not swallow the rest, nor take
    # time: a regular expression that tracked strings backtracked exponentially on it (a
    # reviewer: 2 s at 22 characters, no end at a real file's length)
    text = b"#1=X('Bob's part');\n#2=B(" + b"a" * 100_000 + b");\n#3=Y('it'';s');"
    ents = _entities(text)
    assert ents[1] == b"X('Bob's part')" and ents[2] == b"B(" + b"a" * 100_000 + b")"
    assert ents[3] == b"Y('it'';s')"
    assert 4 not in _entities(b"#4=Z(1)")     # not ended by a ';'


def test_unknown_solid_lists_what_can_be_given():
    # (session 21's sweep: a Pro/ENGINEER assembly with six BOLTs listed 'BOLT' six times
    # on a name it did not know, none of which takes one bolt: a shared name takes every
    # solid that has it, a path takes one)
    from solidray.cad_import import select_solids
    names = ["PLATE", "BOLT", "BOLT"]
    paths = ["A/PLATE", "A/B/BOLT", "A/B/BOLT#2"]
    assert select_solids(names, "BOLT", paths) == [1, 2]
    assert select_solids(names, "A/B/BOLT#2", paths) == [2]
    with pytest.raises(ValueError, match=r"no solid named 'BOLT#2'; solids: 'PLATE', "
                                         r"'A/B/BOLT', 'A/B/BOLT#2'$"):
        select_solids(names, "BOLT#2", paths)
    many = [f"s{i}" for i in range(25)]
    with pytest.raises(ValueError, match="'s19' and 5 more$"):
        select_solids(many, "x", many)


def test_label_without_a_name_is_unnamed():
    # (session 19: OCP's FindAttribute on a label without the attribute dereferences a null
    # handle; an Autodesk Inventor 2020 file whose two bodies are sub-shapes of their part
    # with no names of their own killed the import with a segmentation fault)
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDF import TDF_TagSource
    from OCP.TDocStd import TDocStd_Document
    from solidray.cad_import import _label_name
    doc = TDocStd_Document(TCollection_ExtendedString("XmlOcaf"))
    assert _label_name(TDF_TagSource.NewChild_s(doc.Main())) == ""


def test_instances_named_by_label_entries_take_their_products_names(tmp_path):
    # (FreeCAD's exporter, OCCT 7.1, names an assembly's instances by its document's label
    # entries, NEXT_ASSEMBLY_USAGE_OCCURRENCE('1','=>[0:1:1:1]', ..): the solids were
    # called '=>[0:1:1:1]' where the products are 'Head' and 'Pin')
    text = (MODELS / "assembly_two.step").read_text()
    for k, name in ((1, "base"), (2, "post")):
        text = text.replace(f"NEXT_ASSEMBLY_USAGE_OCCURRENCE('{k}','{name}'",
                            f"NEXT_ASSEMBLY_USAGE_OCCURRENCE('{k}','=>[0:1:1:{k}]'")
    assert "=>[0:1:1:2]" in text
    path = tmp_path / "entries.step"
    path.write_text(text)
    assert [s.name for s in load_step(path).solids] == ["base", "post"]


def test_a_degenerate_edge_that_is_a_curve_opens_the_shell():
    """A file can mark a real edge degenerate (a FreeCAD export of a drawing pin: its blind
    hole's 0.52 mm top circle, no face closing the hole; OCCT's topology and BRepCheck
    call the shell closed): the solid is open, while the real poles of a sphere are not.
    Built here: a box with a blind hole, the hole's ceiling face taken away and its circle
    flagged degenerate."""
    import cadquery as cq
    from OCP.BRep import BRep_Builder
    from OCP.BRepAdaptor import BRepAdaptor_Curve2d
    from OCP.BRepCheck import BRepCheck_Analyzer
    from OCP.BRepGProp import BRepGProp
    from OCP.GeomAbs import GeomAbs_Plane
    from OCP.GProp import GProp_GProps
    from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE
    from OCP.TopoDS import TopoDS, TopoDS_Shell, TopoDS_Solid
    from solidray import cad_import as ci

    def area(f):
        p = GProp_GProps()
        BRepGProp.SurfaceProperties_s(f, p)
        return p.Mass()

    r = 1.5
    box = cq.Workplane().box(10, 10, 4).faces("<Z").workplane().hole(2 * r, 2).val()
    faces = [TopoDS.Face_s(f) for f in ci._explore(box.wrapped, TopAbs_FACE)]
    ceiling = [f for f in faces if abs(area(f) - math.pi * r * r) < 1e-9]
    assert len(ceiling) == 1
    b = BRep_Builder()
    shell = TopoDS_Shell()
    b.MakeShell(shell)
    for f in faces:
        if not f.IsSame(ceiling[0]):
            b.Add(shell, f)
    for e in ci._explore(ceiling[0], TopAbs_EDGE):
        b.Degenerated(TopoDS.Edge_s(e), True)
    solid = TopoDS_Solid()
    b.MakeSolid(solid)
    b.Add(solid, shell)
    assert ci._solid_is_closed(solid) and BRepCheck_Analyzer(solid).IsValid()  # OCCT's view
    why = ci.open_shell_reason(solid)
    # the circle's farthest point from its vertex: a diameter
    assert "degenerate" in why and "cylinder face" in why and "reaching 3 mm" in why
    # and where a face meets such an edge, its gap is charged as that distance
    wall = [f for f in faces if BRepAdaptor_Surface(f).GetType() != GeomAbs_Plane]
    gaps = []
    for f in wall:
        surf = ci.surface_evaluator(BRepAdaptor_Surface(f))
        for e in ci._explore(f, TopAbs_EDGE):
            e = TopoDS.Edge_s(e)
            gaps.append(ci.edge_gap(e, BRepAdaptor_Curve2d(e, f), surf, 1e-9))
    assert max(gaps) == pytest.approx(2 * r, rel=1e-9)
    # the two poles of a sphere are points: nothing to report, nothing to charge
    sphere = cq.Solid.makeSphere(7.0).wrapped
    assert ci.open_shell_reason(sphere) == ""
    for f in ci._explore(sphere, TopAbs_FACE):
        f = TopoDS.Face_s(f)
        surf = ci.surface_evaluator(BRepAdaptor_Surface(f))
        for e in ci._explore(f, TopAbs_EDGE):
            e = TopoDS.Edge_s(e)
            assert ci.edge_gap(e, BRepAdaptor_Curve2d(e, f), surf, 1e-9) < 1e-12


def test_bodies_of_one_part_are_told_apart(tmp_path):
    """Two disjoint bodies in one part (one product, one shape representation): both
    load, with paths that differ, and mass_properties labels each by its path, since
    they share the part's name."""
    import cadquery as cq
    from OCP.Interface import Interface_Static
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer
    from solidray.massprops import mass_properties
    a = cq.Solid.makeBox(10, 10, 10)
    b = cq.Solid.makeBox(5, 5, 5, cq.Vector(20, 0, 0))
    path = tmp_path / "two_bodies.step"
    # (OCCT writes a compound as an assembly of one product per body, each named, unless
    # told not to; a global setting, restored)
    w = STEPControl_Writer()
    keep = Interface_Static.IVal_s("write.step.assembly")
    try:
        assert Interface_Static.SetIVal_s("write.step.assembly", 0)
        w.Transfer(cq.Compound.makeCompound([a, b]).wrapped, STEPControl_AsIs)
        w.Write(str(path))
    finally:
        Interface_Static.SetIVal_s("write.step.assembly", keep)
    assert path.read_text().count("MANIFOLD_SOLID_BREP") == 2
    assert path.read_text().count("PRODUCT(") == 1
    m = load_step(path)
    assert len(m.solids) == 2
    assert m.solids[0].name == m.solids[1].name
    assert m.solids[0].path != m.solids[1].path
    r = mass_properties(m, 1e-3)
    assert [s.name for s in r.solids] == [s.path for s in m.solids]
    assert sorted(s.volume for s in r.solids) == pytest.approx([125.0, 1000.0], rel=1e-3)
    # the bodies' own names, where the file gives them (MANIFOLD_SOLID_BREP('Body1', ..),
    # as Fusion 360 and Inventor 2020 write several bodies of one part)
    named = tmp_path / "named_bodies.step"
    text = path.read_text()
    for body in ("Cube", "Small"):
        text = text.replace("MANIFOLD_SOLID_BREP(''", f"MANIFOLD_SOLID_BREP('{body}'", 1)
    named.write_text(text)
    assert sorted(s.name for s in load_step(named).solids) == ["Cube", "Small"]
    # one of them asked for by its path: only it is fitted, and it keeps its label
    second = m.solids[1].path
    one = load_step(path, solid=second)
    assert [s.path for s in one.solids] == [second] and one.all_solid_names == [
        s.name for s in m.solids]
    assert len(one.faces) == 6 and one.length_scale == m.length_scale
    r1 = mass_properties(path, 1e-3, solid=second)
    assert [s.name for s in r1.solids] == [second]
    assert r1.solids[0].volume == pytest.approx(r.solids[1].volume, rel=1e-3)


def test_refit_fits_one_solid_again_from_its_kept_shape():
    """Model.refit: solid ``index`` fitted to another relative tolerance from the OCCT
    solid the import kept, as a one-solid model; the model itself is not changed."""
    model = load_step(MODELS / "assembly_two.step")
    before = (len(model.patches), [f.fit_error for f in model.faces], model.tolerance)
    k = next(i for i, s in enumerate(model.solids) if s.name == "post")
    fine = model.refit(k, 1e-9)
    assert [s.name for s in fine.solids] == ["post"]
    assert fine.solids[0].path == model.solids[k].path
    assert fine.file_unit == model.file_unit and fine.relative_tolerance == 1e-9
    own = model.solid_model(k)
    assert len(fine.patches) > len(own.patches)
    assert fine.fit_error < own.fit_error and fine.fit_error <= 1e-9 * fine.solids[0].length_scale
    assert (len(model.patches), [f.fit_error for f in model.faces], model.tolerance) == before
    with pytest.raises(CadImportError):
        model.refit(k, 0.0)
