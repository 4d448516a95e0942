"""Crossings and spans on closed patch solids, against independent chord lengths."""
from __future__ import annotations

import numpy as np
import pytest

from solidray.allhits import all_hits, build_bvh
from solidray.grouping import spans
from solidray.patchset import PatchSet

from reference import ray_patch_roots, random_rotation
from solids import bulged_cube, cube, divergence_volume, flip, torus


def box_chord(o, d, lo=(0, 0, 0), hi=(1, 1, 1)):
    """Exact chord length of rays (t >= 0) through an axis-aligned box."""
    d = d / np.linalg.norm(d, axis=1)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (np.asarray(lo) - o) / d
        b = (np.asarray(hi) - o) / d
    inside = (o >= lo) & (o <= hi)
    a = np.where(d == 0, np.where(inside, -np.inf, np.inf), a)
    b = np.where(d == 0, np.where(inside, np.inf, -np.inf), b)
    t0 = np.maximum(np.minimum(a, b).max(axis=1), 0.0)
    t1 = np.maximum(a, b).min(axis=1)
    return np.where(t1 > t0, t1 - t0, 0.0)


def root_chord(P, o, d):
    """Chord length through closed patches from exact roots, alternating entry/exit."""
    dn = d / np.linalg.norm(d)
    ts = []
    for p in P:
        # only patches whose control-point box the ray meets can hold a root
        lo, hi = p.min(axis=(0, 1)) - 1e-9, p.max(axis=(0, 1)) + 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (lo - o) / dn, (hi - o) / dn
        a = np.where(dn == 0, np.where((o >= lo) & (o <= hi), -np.inf, np.inf), a)
        b = np.where(dn == 0, np.where((o >= lo) & (o <= hi), np.inf, -np.inf), b)
        if np.minimum(a, b).max() > np.maximum(a, b).min():
            continue
        for u, v, t in ray_patch_roots(p, o, dn, seeds=12):
            ts.append(t)
    ts = np.sort(ts)
    if ts.size:  # roots on a shared patch edge appear twice
        ts = ts[np.r_[True, np.diff(ts) > 1e-9]]
    assert ts.size % 2 == 0, ts
    return float(np.sum(ts[1::2] - ts[0::2]))


def span_chord(s, n):
    return np.bincount(s.ray, weights=s.t_exit - s.t_enter, minlength=n)


def random_rays(rng, n, center, radius):
    """Rays from a sphere around the solid through random points near it."""
    a = rng.normal(size=(n, 3))
    a /= np.linalg.norm(a, axis=1)[:, None]
    o = center + 3.0 * radius * a
    target = center + rng.uniform(-1, 1, (n, 3)) * radius
    return o, target - o


# ---------------------------------------------------------------------------------------
# Robustness: many random rays, zero inconsistent


@pytest.mark.parametrize("name", ["cube", "bulged", "torus"])
def test_100k_random_rays_zero_inconsistent(name):
    rng = np.random.default_rng({"cube": 1, "bulged": 2, "torus": 3}[name])
    P = {"cube": cube, "bulged": bulged_cube, "torus": torus}[name]()
    R = random_rotation(rng)
    P = P @ R.T
    lo, hi = P.min(axis=(0, 1, 2)), P.max(axis=(0, 1, 2))
    o, d = random_rays(rng, 100_000, 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo))
    s = spans(P, o, d, repair=False)
    assert s.detected == 0 and len(s.inconsistent) == 0
    assert len(s) > 20_000
    # spot-check chords against exact roots
    L = span_chord(s, len(o))
    for r in rng.choice(len(o), 40, replace=False):
        assert abs(L[r] - root_chord(P, o[r], d[r])) < 1e-9


@pytest.mark.parametrize("scale", [1e-6, 1e6, 1e20])
def test_spans_do_not_depend_on_the_scale(scale):
    # Regression (session 11): Newton's t-step was clipped at 1 world unit, so on a part
    # 1e6 across it crawled and failed where the chip's t was tens of units off along a
    # grazing ray: 11 of these 20k rays came back inconsistent at 1e6 (0 at 1), and mass
    # properties of the scaled cube left 3864 of 60k rays inconsistent
    from solidray.massprops import ray_frame
    rng = np.random.default_rng(0)
    P = bulged_cube()
    fr = ray_frame(P)
    a = rng.uniform(fr.lo[0], fr.hi[0], 20_000)
    b = rng.uniform(fr.lo[1], fr.hi[1], 20_000)
    o = fr.origins(a, b)
    d = np.broadcast_to(fr.axes[2], o.shape)
    ref = spans(P, o, d, repair=False)
    got = spans(P * scale, o * scale, d, repair=False)
    assert ref.detected == 0 and got.detected == 0
    assert np.array_equal(got.ray, ref.ray)
    np.testing.assert_allclose(got.t_enter / scale, ref.t_enter, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.t_exit / scale, ref.t_exit, rtol=0, atol=1e-12)


def test_spans_refuse_coordinates_beyond_their_range():
    # (a bulged cube scaled by 1e80 gave a ray through it no span and no inconsistent ray)
    with pytest.raises(ValueError, match="2\\*\\*240"):
        spans(bulged_cube() * 1e80, [[0.3e80, 0.4e80, -2e80]], [[0.01, 0.02, 1.0]])


def test_spans_refuse_origins_too_far_for_float64():
    """Regression (session 14, a helper's hunt): from 5e14 sizes away a ray lost its span
    silently (from 2e13 its chord was 10-35% off).  Past 2**40 sizes it is refused; from
    1e9 sizes the chord is still right to float64's placement of the ray."""
    d = np.array([[0.3, 0.4, 1.0]]) / np.linalg.norm([0.3, 0.4, 1.0])
    target = np.array([[0.5, 0.5, 0.5]])
    ok = spans(cube(), target - 1e9 * np.sqrt(3) * d, d)
    assert abs(ok.length.sum() - box_chord(target - 1e9 * np.sqrt(3) * d, d)[0]) < 1e-5
    with pytest.raises(ValueError, match="times the model's size"):
        spans(cube(), target - 1e13 * np.sqrt(3) * d, d)
    # (no patches: nothing to measure the distance by, and no spans, as before the check)
    assert len(spans(np.zeros((0, 4, 4, 3)), target - d, d)) == 0


def test_cube_chords_exact_and_rotated():
    rng = np.random.default_rng(4)
    o, d = random_rays(rng, 5000, np.full(3, 0.5), 0.9)
    s = spans(cube(), o, d)
    np.testing.assert_allclose(span_chord(s, len(o)), box_chord(o, d), atol=1e-12)
    R = random_rotation(rng)
    sr = spans(cube() @ R.T, o @ R.T, d @ R.T)
    np.testing.assert_allclose(span_chord(sr, len(o)), box_chord(o, d), atol=1e-12)


def test_refine_off_is_chip_accuracy():
    rng = np.random.default_rng(5)
    o, d = random_rays(rng, 2000, np.full(3, 0.5), 0.9)
    s = spans(bulged_cube(), o, d, refine=False, repair=False)
    s1 = spans(bulged_cube(), o, d)
    assert s1.detected == 0
    # the chip alone leaves grazing rays with separate runs of boxes: detected, not integrated
    assert len(np.unique(s.inconsistent)) < 0.02 * len(o)
    ok = np.setdiff1d(np.arange(len(o)), s.inconsistent)
    err = np.abs(span_chord(s, len(o)) - span_chord(s1, len(o)))[ok]
    # two crossings, each within a result box: the depth-21 subpatch (of a unit patch)
    # and the rounding model's padding on both sides, 2**G + 3 D + pre grid units each
    from solidray.kernel import KernelConfig

    cfg = KernelConfig()
    pad = (2.0 ** cfg.guard_bits + 3 * cfg.max_depth + 2) * 2.0 ** -(cfg.bits + cfg.guard_bits)
    box = 2.0 ** -cfg.max_depth + 2 * pad
    assert err.max() < 2 * box * 1.5 * 2
    assert err.max() > 1e-12                       # and the chip alone is not exact


# ---------------------------------------------------------------------------------------
# The stiff rays


def test_rays_through_patch_edges_face_edges_and_vertices():
    P = bulged_cube(0.2)
    pts = np.array([[0.5, 0.0, 0.0], [1.0, 0.5, 1.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0],
                    [0.0, 1.0, 0.3], [0.25, 0.0, 1.0]])
    o = pts + np.array([[-0.3, -2.0, -1.5], [2.0, 0.3, 1.0], [-1.0, -1.2, -1.4],
                        [1.3, 1.1, 1.2], [-1.5, 1.0, -0.2], [0.2, -1.0, 1.5]])
    d = pts - o
    s = spans(P, o, d)
    assert s.detected == 0
    L = span_chord(s, len(o))
    for r in range(len(o)):
        assert abs(L[r] - root_chord(P, o[r], d[r])) < 1e-9, r
    # a ray through a vertex of the plain cube along the body diagonal
    sv = spans(cube(), [[-1.0, -1.0, -1.0]], [[1.0, 1.0, 1.0]])
    assert len(sv) == 1 and abs(sv.length[0] - np.sqrt(3)) < 1e-12


def test_ray_lying_in_flat_face():
    # along the top face z = 1 of the cube, and across it diagonally
    o = np.array([[-0.5, 0.3, 1.0], [-0.5, -0.5, 1.0], [0.5, -1.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    s = spans(cube(), o, d)
    # a ray in the boundary plane touches: no volume, never inconsistent
    assert len(s.inconsistent) == 0
    assert np.all(span_chord(s, 3) < 1e-6)


def _step_of(tmp_path, name, shape):
    import cadquery as cq
    from solidray.cad_import import load_step
    path = tmp_path / f"{name}.step"
    cq.exporters.export(shape, str(path))
    return load_step(path)


def test_rays_partly_lying_in_a_face(tmp_path):
    """Regression (session 14, a helper's hunt): a ray that runs inside, then along a face
    (or along a face, then inside) had its exit or entry in the middle of the run, off by
    2.5-5 mm.  Its spans are now the interior's, as a ray lying in a face from outside is
    a touch.  L-shape: A = [0, 10]^3 and B = [0, 5] x [0, 10] x [10, 20]."""
    import cadquery as cq
    W = cq.Workplane
    m = _step_of(tmp_path, "lshape", W().box(10, 10, 10, centered=False).union(
        W().box(5, 10, 10, centered=False).translate((0, 0, 10))).val())
    r2 = np.sqrt(2.0)
    rays = [((-5, 5, 10), (1, 0, 0), (5, 10)),           # inside, then in A's top face
            ((15, 5, 10), (-1, 0, 0), (10, 15)),         # in A's top face, then inside
            ((5, 5, -5), (0, 0, 1), (5, 15)),            # inside A along x = 5, then in B's face
            ((5, 5, 25), (0, 0, -1), (15, 25)),
            ((-5, -5, 10), (1, 1, 0), (5 * r2, 10 * r2)),
            ((7, 5, 10), (-1, 0, 0), (2, 7))]            # from A's top face, inward
    s = spans(m, [r[0] for r in rays], [r[1] for r in rays])
    assert len(s.inconsistent) == 0
    for k, (_, _, (a, b)) in enumerate(rays):
        sel = s.ray == k
        assert sel.sum() == 1, k
        assert abs(s.t_enter[sel][0] - a) < 1e-9 and abs(s.t_exit[sel][0] - b) < 1e-9, (
            k, s.t_enter[sel], s.t_exit[sel])


def test_rays_lying_in_a_face_from_outside_or_on_it(tmp_path):
    """Regression (session 14): of 200 rays lying in a box's top face, cast from outside,
    36 had a span over the whole face (Newton wandered along the run, off the patch, and
    dropped it: the rays then entered and left through the side faces' edges) and the
    rest a touch; a ray starting in a face and running along it had a span to 0.75 of the
    face's edge.  Now all are touches, or empty at the origin."""
    import cadquery as cq
    m = _step_of(tmp_path, "box", cq.Workplane().box(10, 20, 30).val())   # top z = 15
    rng = np.random.default_rng(0)
    ang = rng.uniform(0, 2 * np.pi, 200)
    d = np.stack([np.cos(ang), np.sin(ang), 0 * ang], 1)
    o = np.stack([rng.uniform(-3, 3, 200), rng.uniform(-3, 3, 200), np.full(200, 15.0)], 1)
    far = spans(m, o - 60 * d, d)
    assert len(far.inconsistent) == 0 and len(far) == 0
    on = spans(m, np.array([[-5.0, 0, 0], [-5.0, 0, 0], [-5.0, -9.9, 0], [0.0, 0, 15.0]]),
               np.array([[0, 1.0, 0], [0, 0, 1.0], [0, 1.0, 0], [0.6, 0.8, 0]]))
    assert len(on.inconsistent) == 0 and np.all(on.length <= 1e-9), on.length


def test_spans_at_a_cone_apex(tmp_path):
    """Regression (session 14, a helper's hunt): near a cone's apex, where 2**D subpatches
    of each patch hold the point, rays overflowed max_results and were searched shallower:
    the axis ray of a 10 mm cone left it 9e-3 mm short of the apex, rays just below the
    apex (chord up to 1.2e-3 of the height) lost their span, and a ray from the apex
    entered 9.3e-3 mm late.  The patches next to the apex are now split toward it
    (cad_import.refine_degenerate_edges): 1e-5 mm or better."""
    import cadquery as cq
    r, h = 5.0, 10.0
    m = _step_of(tmp_path, "cone", cq.Solid.makeCone(r, 0.0, h))   # apex (0, 0, h)
    axis = spans(m, [[0.0, 0.0, -h]], [[0.0, 0.0, 1.0]])
    assert len(axis) == 1 and abs(axis.t_enter[0] - h) < 1e-9
    assert abs(axis.t_exit[0] - 2 * h) < 2e-5, axis.t_exit
    e = h * np.array([1.2e-3, 1e-3, 5e-4, 1e-4])
    o = np.column_stack([np.full(4, -2 * r), np.zeros(4), h - e])
    below = spans(m, o, np.tile([1.0, 0.0, 0.0], (4, 1)))
    L = np.bincount(below.ray, weights=below.length, minlength=4)
    np.testing.assert_allclose(L, 2 * r * e / h, atol=1e-5)
    down = np.array([[0.0897, 0.0518, -0.9946]])
    apex = spans(m, [[0.0, 0.0, h]], down)
    assert len(apex) == 1 and apex.t_enter[0] < 2e-5


def test_ray_tangent_to_bulge_and_grazing_edge():
    P = bulged_cube(0.3)
    # the top bulge's highest point is at (0.5, 0.5, 1 + 0.3 * 9/16)
    top = 1.0 + 0.3 * 0.5625
    o = np.array([[-1.0, 0.5, top], [-1.0, 0.5, top - 1e-4], [-1.0, -1.0, 1.0 + 1e-7]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    s = spans(P, o, d)
    assert len(s.inconsistent) == 0
    L = span_chord(s, 3)
    assert L[0] < 1e-3                                # tangent: touch, at most a sliver
    assert abs(L[1] - root_chord(P, o[1], d[1])) < 1e-6
    assert L[2] == pytest.approx(root_chord(P, o[2], d[2]), abs=1e-6)


def test_rays_starting_inside_and_axis_parallel():
    rng = np.random.default_rng(6)
    o = rng.uniform(0.1, 0.9, (300, 3))
    d = rng.normal(size=(300, 3))
    d[:100] = np.eye(3)[rng.integers(0, 3, 100)] * rng.choice([-1, 1], (100, 1))
    s = spans(bulged_cube(0.2), o, d)
    assert s.detected == 0
    L = span_chord(s, 300)
    assert np.all(s.t_enter[np.isin(s.ray, np.arange(300))] >= 0)
    for r in range(0, 300, 15):
        dn = d[r] / np.linalg.norm(d[r])
        ts = sorted(t for p in bulged_cube(0.2) for _, _, t in ray_patch_roots(p, o[r], dn, seeds=12))
        assert abs(L[r] - ts[0]) < 1e-9, r            # inside: the span runs from 0 to the exit


# ---------------------------------------------------------------------------------------
# Several shells and solids


def test_hollow_solid_nested_shells():
    inner = flip(cube(lo=(0.3, 0.3, 0.3), size=0.4))
    P = np.concatenate([cube(), inner])
    assert divergence_volume(P) == pytest.approx(1 - 0.4 ** 3)
    rng = np.random.default_rng(7)
    o, d = random_rays(rng, 3000, np.full(3, 0.5), 0.9)
    s = spans(P, o, d)
    assert s.detected == 0
    expect = box_chord(o, d) - box_chord(o, d, (0.3,) * 3, (0.7,) * 3)
    np.testing.assert_allclose(span_chord(s, len(o)), expect, atol=1e-12)
    assert np.bincount(s.ray).max() == 2


def test_two_solids_touching_along_a_face():
    P = np.concatenate([cube(), cube(lo=(1, 0, 0))])
    ps = PatchSet.from_patches(P, solid=np.repeat([0, 1], 6))
    rng = np.random.default_rng(8)
    o, d = random_rays(rng, 3000, np.array([1.0, 0.5, 0.5]), 1.2)
    s = spans(ps, o, d)
    assert s.detected == 0 and s.n_solids == 2
    for k, lo, hi in ((0, (0, 0, 0), (1, 1, 1)), (1, (1, 0, 0), (2, 1, 1))):
        sel = s.solid == k
        L = np.bincount(s.ray[sel], weights=s.length[sel], minlength=len(o))
        np.testing.assert_allclose(L, box_chord(o, d, lo, hi), atol=1e-12)


# ---------------------------------------------------------------------------------------
# A cracked solid


def test_cracked_solid_is_detected_and_never_integrated_silently():
    gap = 1e-9
    P = cube()
    P[5, :, :, 0] += gap                 # the x = 1 face moves out: slots along its edges
    ys = np.linspace(0.1, 0.9, 50)
    # rays entering through the slot between the top face's edge and the moved face
    pts = np.column_stack([np.full(50, 1.0 + gap / 2), ys, np.ones(50)])
    d = np.tile([-1.0, 0.0, -1.0], (50, 1))
    o = pts - 2.0 * d
    s = spans(P, o, d, repair=False)
    assert s.detected == 50 and len(np.unique(s.inconsistent)) == 50
    assert len(s) == 0                    # nothing integrated
    assert all(r for r in s.reason)
    # repaired: re-cast from nudged origins, and then the chords are right
    sr = spans(P, o, d)
    assert sr.detected == 50 and sr.repaired + len(np.unique(sr.inconsistent)) == 50
    assert sr.repaired > 0
    ok = np.setdiff1d(np.arange(50), sr.inconsistent)
    L = span_chord(sr, 50)[ok]
    np.testing.assert_allclose(L, np.sqrt(2.0), atol=1e-6)
    assert np.all(np.linalg.norm(sr.nudge[ok], axis=1) > 0)
    # an uncracked cube: same rays, no inconsistency
    assert spans(cube(), o, d).detected == 0


def test_spans_reject_nearest_mode_and_bad_input():
    from solidray.kernel import KernelConfig
    with pytest.raises(ValueError, match="all-intersections"):
        spans(cube(), [[0, 0, -1.0]], [[0, 0, 1.0]], KernelConfig(mode="nearest"))
    with pytest.raises(ValueError):
        spans(cube(), [[0, 0, np.nan]], [[0, 0, 1.0]])


# ---------------------------------------------------------------------------------------
# Trimmed CAD models


@pytest.mark.parametrize("name", ["box_with_holes", "plate_many_holes", "torus", "cone"])
def test_cad_models_random_rays_consistent(name):
    import os
    from solidray.cad_import import load_step
    path = os.path.join(os.path.dirname(__file__), "..", "models", f"{name}.step")
    m = load_step(path)
    cp = m.patches.control_points
    lo, hi = cp.min(axis=(0, 1, 2)), cp.max(axis=(0, 1, 2))
    rng = np.random.default_rng(9)
    o, d = random_rays(rng, 3000, 0.5 * (lo + hi), 0.3 * np.linalg.norm(hi - lo))
    s = spans(m, o, d, repair=False)
    assert s.detected == 0
    assert len(np.unique(s.ray)) > 1000
    assert np.all(s.t_exit > s.t_enter)


@pytest.mark.parametrize("name", ["box_with_holes", "vase", "filleted_bracket"])
def test_origins_inside_cad_solids_agree_with_occt(name):
    # Rays from random points of the box, in random directions: a span holding t = 0
    # says the origin is inside; OCCT's point classifier is the independent reference
    # (session 11: 2400 origins over six models, random directions, no mismatch)
    import os
    import cadquery as cq
    from OCP.BRepClass3d import BRepClass3d_SolidClassifier
    from OCP.gp import gp_Pnt
    from OCP.TopAbs import TopAbs_IN, TopAbs_OUT
    from solidray.cad_import import load_step
    path = os.path.join(os.path.dirname(__file__), "..", "models", f"{name}.step")
    m = load_step(path)
    cp = m.patches.control_points.reshape(-1, 3)
    lo, hi = cp.min(axis=0), cp.max(axis=0)
    rng = np.random.default_rng(11)
    o = lo + rng.uniform(size=(300, 3)) * (hi - lo)
    s = spans(m, o, rng.normal(size=(300, 3)))
    assert len(s.inconsistent) == 0
    inside = np.zeros(len(o), bool)
    inside[s.ray[(s.t_enter <= 0.0) & (s.t_exit >= 0.0)]] = True
    cls = BRepClass3d_SolidClassifier(cq.importers.importStep(path).val().wrapped)
    states = []
    for p in o:
        cls.Perform(gp_Pnt(*p), 1e-9)
        states.append(cls.State())
    states = np.array(states)
    known = (states == TopAbs_IN) | (states == TopAbs_OUT)
    assert known.sum() > 290 and 30 < inside.sum() < 290
    assert np.array_equal(inside[known], (states == TopAbs_IN)[known])


# ---------------------------------------------------------------------------------------
# The compiled steps reproduce numpy's arithmetic (bench/grouping.py compares the whole
# pipeline bit for bit with its numpy predecessor)


def test_compiled_patch_evaluation_is_patch_derivatives_bit_for_bit():
    from numba import njit
    from solidray.bezier import eval_patch_at, patch_derivatives

    @njit
    def many(cp, idx, u, v, out):
        for k in range(u.shape[0]):
            out[k] = eval_patch_at(cp, idx[k], u[k], v[k])

    rng = np.random.default_rng(10)
    cp = rng.normal(size=(20, 4, 4, 3)) * np.exp(rng.normal(size=(20, 1, 1, 3)) * 4)
    n = 20000
    idx = rng.integers(0, 20, n)
    u, v = rng.uniform(-1, 2, n), rng.uniform(-1, 2, n)
    u[:100], v[100:200] = 0.0, 1.0
    out = np.empty((n, 9))
    many(cp, idx, u, v, out)
    S, Su, Sv = patch_derivatives(cp, u, v, idx)
    assert np.array_equal(out, np.hstack([S, Su, Sv]))


def test_compiled_3x3_solve_is_backward_stable():
    """Newton's 3x3 solve against the bound of partial pivoting and against numpy.

    Higham (Accuracy and Stability, Thm 9.5): ``|A x - f|_inf <= gamma_9 |L|_inf |U|_inf
    |x|_inf`` with ``|L|_inf <= 3`` and ``|U|_inf <= 3 rho |A|_inf``, growth ``rho <= 4``;
    the check's own float residual adds a few u more.  The singularity flag must be set
    for structurally singular systems and never for clearly regular ones (numpy's det
    decides, which does not tie the test to one LAPACK's last bits).
    """
    from numba import njit
    from solidray.grouping import _lu_solve3

    @njit
    def solve_all(J, F, x, ok):
        for k in range(J.shape[0]):
            a, f = J[k], F[k]
            ok[k], x[k, 0], x[k, 1], x[k, 2] = _lu_solve3(
                a[0, 0], a[0, 1], a[0, 2], a[1, 0], a[1, 1], a[1, 2], a[2, 0], a[2, 1],
                a[2, 2], f[0], f[1], f[2])

    rng = np.random.default_rng(11)
    J = np.concatenate([rng.normal(size=(5000, 3, 3)) * np.exp(rng.normal(size=(5000, 3, 3))),
                        rng.integers(-2, 3, (5000, 3, 3)).astype(float),     # ties, singular
                        rng.normal(size=(2000, 3, 3)) * 10.0 ** rng.integers(-160, 160, (2000, 3, 1))])
    F = rng.normal(size=(J.shape[0], 3))
    x = np.zeros_like(F)
    ok = np.zeros(J.shape[0], bool)
    solve_all(J, F, x, ok)
    # Flags: structurally singular (a zero row or column) -> not ok; clearly regular -> ok
    zero_line = (np.abs(J).sum(axis=2) == 0).any(axis=1) | (np.abs(J).sum(axis=1) == 0).any(axis=1)
    assert zero_line.sum() > 100 and not ok[zero_line].any()
    with np.errstate(all="ignore"):
        rows = np.linalg.norm(J, axis=2).prod(axis=1)
        det = np.linalg.det(J)
        regular = np.isfinite(det) & (det != 0) & (np.abs(det) >= 1e-8 * rows)
    assert regular.sum() > 11000 and ok[regular].all()
    # Residuals within the backward-stability bound, for every system it solved
    u = 2.0 ** -53
    g9 = 9 * u / (1 - 9 * u)
    An = np.abs(J).sum(axis=2).max(axis=1)
    xn = np.abs(x).max(axis=1)
    r = np.abs(np.einsum("kij,kj->ki", J, x) - F).max(axis=1)
    bound = (g9 * 3 * 3 * 4 + 6 * u) * An * xn + 2 * u * np.abs(F).max(axis=1)
    # (in the block scaled by 10**(+-160) a true solution can leave the float range)
    fin = ok & np.isfinite(x).all(axis=1)
    assert fin[:10000].sum() == ok[:10000].sum() and np.all(r[fin] <= bound[fin])
    # and the solution itself where the system is well conditioned
    good = ok & (np.linalg.cond(J) < 1e6)
    ref = np.linalg.solve(J[good], F[good][..., None])[..., 0]
    assert good.sum() > 9000
    np.testing.assert_allclose(x[good], ref, rtol=1e-8, atol=0)


def test_compiled_reductions_and_orders_match_numpy():
    from solidray import grouping as g
    rng = np.random.default_rng(12)
    a = rng.normal(size=(1000, 3)) * np.exp(rng.normal(size=(1000, 3)) * 3)
    b = rng.normal(size=(1000, 3))
    nrm = np.array([g._norm3(*r) for r in a])
    dot = np.array([g._dot3(*r, *s) for r, s in zip(a, b)])
    assert np.array_equal(nrm, np.linalg.norm(a, axis=1))
    assert np.array_equal(dot, np.einsum("ij,ij->i", a, b))
    vals = [0.0, -0.0, 1.0, np.nan, -np.inf]
    for x in vals:
        for y in vals:
            for ours, theirs in ((g._minimum, np.minimum), (g._maximum, np.maximum)):
                r, e = ours(x, y), float(theirs(x, y))
                assert (np.isnan(r) and np.isnan(e)) or (r == e and np.signbit(r) == np.signbit(e))
    # the results' order: (ray, patch, t_in) stably, NaN last, in ray order or not
    n = 3000
    ray = np.sort(rng.integers(0, 300, n))
    patch = rng.integers(0, 4, n)
    t_in = rng.integers(0, 50, n).astype(float)
    t_in[rng.random(n) < 0.02] = np.nan
    assert np.array_equal(g._hit_order(ray, patch, t_in), np.lexsort((t_in, patch, ray)))
    ray = rng.permutation(ray)
    assert np.array_equal(g._hit_order(ray, patch, t_in), np.lexsort((t_in, patch, ray)))
    order = g._lexsort3(ray, patch, t_in)
    assert np.array_equal(order, np.lexsort((t_in, patch, ray)))
    s = order
    assert np.array_equal(g._lexsort3(ray[s], patch[s], t_in[s]), np.arange(n))


# ---------------------------------------------------------------------------------------
# A shallow chip with a deep re-cast of the rays in doubt


def test_shallow_chip_with_deep_recast_matches_full_depth():
    from solidray.kernel import KernelConfig
    P = torus()
    rng = np.random.default_rng(21)
    d = np.array([0.29, 0.25, 0.92])
    d /= np.linalg.norm(d)
    # rays across the whole torus, half of them crowded near its outer silhouette
    e1 = np.cross(d, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    a = rng.uniform(-3.0, 3.0, 4000)
    b = rng.uniform(-3.0, 3.0, 4000)
    ang = rng.uniform(0.0, 2.0 * np.pi, 4000)
    rad = 2.75 + rng.normal(0.0, 0.05, 4000)
    a[:2000], b[:2000] = (rad * np.cos(ang))[:2000], (rad * np.sin(ang))[:2000]
    o = a[:, None] * e1 + b[:, None] * e2 - 10.0 * d
    D = np.tile(d, (4000, 1))
    full = spans(P, o, D, KernelConfig(max_depth=21))
    plain = spans(P, o, D, KernelConfig(max_depth=8), repair=False)
    deep = spans(P, o, D, KernelConfig(max_depth=8), repair_config=KernelConfig(max_depth=21))
    assert deep.deepened > 0 or deep.detected > 0          # the re-cast path is exercised
    assert deep.repaired + len(np.unique(deep.inconsistent)) == deep.detected
    assert len(np.unique(full.inconsistent)) == 0 and len(np.unique(deep.inconsistent)) == 0
    Lf, Ld, Lp = span_chord(full, 4000), span_chord(deep, 4000), span_chord(plain, 4000)
    np.testing.assert_allclose(Ld, Lf, rtol=0, atol=1e-9)
    # the crossings that sent rays to the deep chip are flagged in the shallow cast
    cr = plain.crossings
    flagged = np.unique(cr.ray[(cr.kind == 0) | cr.folded | ~cr.polished])
    assert np.setdiff1d(np.flatnonzero(np.abs(Lp - Lf) > 1e-9), np.concatenate(
        [flagged, np.unique(plain.inconsistent)])).size == 0


def test_repair_config_must_be_all_mode():
    from solidray.kernel import KernelConfig
    o = np.array([[0.5, 0.5, -1.0]])
    d = np.array([[0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="all-intersections"):
        spans(cube(), o, d, repair_config=KernelConfig(max_depth=21, mode="nearest"))


def test_lexsort3_is_numpys_lexsort():
    """_lexsort3's shortcuts (in order already; in ray order, each ray's run sorted
    alone) give np.lexsort((t, solid, ray)) exactly: ties kept in order, NaN last."""
    from solidray.grouping import _lexsort3

    rng = np.random.default_rng(1)
    for trial in range(120):
        n = int(rng.integers(0, 2000))
        ray = rng.integers(0, n // 3 + 1, n)
        if trial % 3:
            ray = np.sort(ray)          # a cast's order: the run-by-run path
        solid = rng.integers(0, 3, n)
        if trial % 2:
            t = rng.choice(np.array([0.0, 1.0, 2.0, np.nan, -1.0, 0.5]), n)   # many ties
        else:
            t = rng.normal(size=n)
        order = np.lexsort((t, solid, ray))
        np.testing.assert_array_equal(_lexsort3(ray, solid, t), order)
        # already sorted: the identity
        np.testing.assert_array_equal(_lexsort3(ray[order], solid[order], t[order]),
                                      np.arange(n))
