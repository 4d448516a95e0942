"""The chip: rounding bound, never losing a true intersection, nearest mode, stiff cases."""
from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from solidray.allhits import all_hits
from solidray.kernel import KernelConfig
from solidray.kernel._chip import split_grid

from reference import (bulged_patch, evaluate, flat_patch, random_rotation, ray_misses_hull_box,
                       ray_patch_roots, subpatch)

CONFIGS = [KernelConfig(), KernelConfig(frame="world"), KernelConfig(bits=12),
           KernelConfig(bits=24, stages=3), KernelConfig(bits=12, stages=2, frame="world")]
IDS = ["L24-ray", "L24-world", "L12-ray", "L24-N3", "L12-N2-world"]


def covered(h, roots, ray=0, patch=0):
    """Indices of roots (u, v, t) not inside some result's parameter box and t-interval."""
    sel = (h.ray == ray) & (h.patch == patch)
    missing = []
    for k, (u, v, t) in enumerate(roots):
        ok = ((h.u0[sel] <= u) & (u <= h.u1[sel]) & (h.v0[sel] <= v) & (v <= h.v1[sel])
              & (h.t_in[sel] <= t) & (t <= h.t_out[sel]))
        if not ok.any():
            missing.append(k)
    return missing


# ---------------------------------------------------------------------------------------
# The rounding model


def test_split_rounding_bound_against_exact_rationals():
    """Each truncating halving stays within the documented one-sided bound 0 <= e <= 3 d."""
    rng = np.random.default_rng(1)
    q = rng.integers(0, 2 ** 48, (3, 4, 4)).astype(np.int64)
    exact = [[[Fraction(int(q[c, i, j])) for j in range(4)] for i in range(4)] for c in range(3)]
    g = np.empty((3, 7, 7), np.int64)
    h = np.empty((7, 4), np.int64)

    def exact_split(pts, a, b):
        # exact de Casteljau on rationals, then pick quadrant (a, b)
        def curve(p):
            ab, bc, cd = (p[0] + p[1]) / 2, (p[1] + p[2]) / 2, (p[2] + p[3]) / 2
            abc, bcd = (ab + bc) / 2, (bc + cd) / 2
            m = (abc + bcd) / 2
            return [p[0], ab, abc, m, bcd, cd, p[3]]
        out = []
        for c in range(3):
            cols = [curve([pts[c][i][j] for i in range(4)]) for j in range(4)]   # 4 x 7
            rows = [curve([cols[j][i] for j in range(4)]) for i in range(7)]     # 7 x 7
            out.append([[rows[3 * a + i][3 * b + j] for j in range(4)] for i in range(4)])
        return out

    cur = q.copy()
    worst = 0.0
    for depth in range(1, 22):
        a, b = rng.integers(0, 2, 2)
        split_grid(cur, g, h)
        cur = g[:, 3 * a:3 * a + 4, 3 * b:3 * b + 4].copy()
        exact = exact_split(exact, a, b)
        for c in range(3):
            for i in range(4):
                for j in range(4):
                    e = exact[c][i][j] - int(cur[c, i, j])
                    assert 0 <= e <= 3 * depth, (depth, float(e))
                    worst = max(worst, float(e) / depth)
    assert worst > 0.5  # the bound is not vacuous: truncation really happens


# ---------------------------------------------------------------------------------------
# Random patches and rays against an independent solver


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_random_patches_every_true_intersection_is_found(cfg):
    rng = np.random.default_rng(7)
    n_roots = 0
    for trial in range(25):
        R = random_rotation(rng)
        P = bulged_patch(rng, bulge=rng.uniform(-0.8, 0.8)) @ R.T
        target = evaluate(P, rng.uniform(0, 1, 3), rng.uniform(0, 1, 3))[0]
        o = target + rng.normal(size=(3, 3)) * 2.0
        d = target - o + rng.normal(scale=0.05, size=(3, 3))
        h = all_hits(P, o, d, cfg)
        for r in range(3):
            roots = ray_patch_roots(P, o[r], d[r])
            n_roots += len(roots)
            assert covered(h, roots, ray=r) == [], (trial, r, roots)
    assert n_roots >= 60


@pytest.mark.parametrize("cfg", CONFIGS[:3], ids=IDS[:3])
def test_results_lie_near_the_surface(cfg):
    """Every result's subpatch is within its own box size of the ray point it reports."""
    rng = np.random.default_rng(3)
    P = bulged_patch(rng, bulge=0.5)
    o = np.column_stack([rng.uniform(0, 1, 200), rng.uniform(0, 1, 200), np.full(200, 3.0)])
    d = np.tile([0.1, 0.2, -1.0], (200, 1))
    h = all_hits(P, o, d, cfg)
    assert len(h) >= 80
    dn = d[0] / np.linalg.norm(d[0])
    for k in range(len(h)):
        Q = subpatch(P, h.u0[k], h.u1[k], h.v0[k], h.v1[k])
        size = np.linalg.norm(Q.max(axis=(0, 1)) - Q.min(axis=(0, 1)))
        x = o[h.ray[k]] + h.t[k] * dn
        dist = np.linalg.norm(Q.reshape(-1, 3) - x, axis=1).min()
        assert dist <= 2.0 * size + 2.0 ** -cfg.bits * 4, (k, dist, size)
        assert h.t_out[k] - h.t_in[k] <= 2.0 * size + 2.0 ** -cfg.bits * 4


def test_result_depth_and_accuracy_termination():
    P = bulged_patch()
    o = np.array([[0.3, 0.4, 2.0]])
    d = np.array([[0.0, 0.0, -1.0]])
    h = all_hits(P, o, d, KernelConfig())
    assert np.all(h.depth == 21)
    ha = all_hits(P, o, d, KernelConfig(accuracy=1e-3))
    assert len(ha) >= 1 and np.all(ha.depth < 21)
    assert np.all(ha.t_out - ha.t_in < 2e-3)
    # fewer subdivisions when the accuracy stops the search early
    assert ha.subdivisions.sum() < h.subdivisions.sum()


@pytest.mark.parametrize("frame", ["ray", "world"])
def test_nearest_agrees_with_minimum_of_all_hits(frame):
    rng = np.random.default_rng(11)
    P = bulged_patch(rng, bulge=0.9)
    # rays through the bulge from the side see it twice or more
    o = np.column_stack([np.full(300, -1.0), rng.uniform(0, 1, 300), rng.uniform(0.0, 0.4, 300)])
    d = np.column_stack([np.ones(300), rng.normal(scale=0.2, size=300), rng.normal(scale=0.1, size=300)])
    ha = all_hits(P, o, d, KernelConfig(frame=frame))
    hn = all_hits(P, o, d, KernelConfig(frame=frame, mode="nearest"))
    multi = 0
    for r in range(300):
        a = ha.t_in[ha.ray == r]
        n = hn.t_in[hn.ray == r]
        assert len(n) == (1 if len(a) else 0)
        if len(a):
            assert n[0] == a.min()
            multi += len(a) > 4
    assert multi > 10
    assert hn.nodes.sum() < ha.nodes.sum()


def test_counters_and_normals():
    P = flat_patch([0, 0, 0], [1, 0, 0], [0, 1, 0])
    h = all_hits(P, [[0.3, 0.3, 1.0]], [[0, 0, -1.0]])
    assert h.results[0] == len(h) >= 1
    assert h.subdivisions[0] >= 21 and h.nodes[0] == 1 + 4 * h.subdivisions[0]
    np.testing.assert_allclose(h.normal, np.tile([0, 0, 1.0], (len(h), 1)), atol=1e-12)
    # orientation follows dS/du x dS/dv for a curved, rotated patch too
    rng = np.random.default_rng(5)
    R = random_rotation(rng)
    Pc = bulged_patch(bulge=0.4) @ R.T
    o = (np.array([0.5, 0.5, 2.0]) @ R.T)[None]
    d = (np.array([0.01, 0.02, -1.0]) @ R.T)[None]
    hc = all_hits(Pc, o, d)
    _, Su, Sv = evaluate(Pc, hc.u, hc.v)
    n = np.cross(Su, Sv)
    n /= np.linalg.norm(n, axis=1)[:, None]
    assert np.all(np.einsum("ij,ij->i", n, hc.normal) > 0.999)


# ---------------------------------------------------------------------------------------
# The stiff and extreme cases


@pytest.mark.parametrize("cfg", CONFIGS[:3], ids=IDS[:3])
def test_ray_tangent_to_curved_patch(cfg):
    # a cylinder-like bulge z = 1 - (2x - 1)^2 type profile; the ray skims the top z = max
    P = bulged_patch(bulge=0.6)
    us = np.linspace(0, 1, 2001)
    S, Su, Sv = evaluate(P, np.full_like(us, 0.5), us)
    top = S[np.argmax(S[:, 2])]
    o = np.array([[top[0] - 2.0, top[1], top[2]]])
    h = all_hits(P, o, [[1.0, 0, 0]], cfg)
    assert len(h) >= 1
    x = o[0] + h.t[:, None] * np.array([1.0, 0, 0])
    assert np.all(np.abs(x[:, 0] - top[0]) < 0.25)


def test_ray_through_silhouette_edge():
    # the ray passes through the patch's own boundary curve, grazing it
    P = bulged_patch(bulge=0.5)
    edge, _, _ = evaluate(P, np.array([1.0]), np.array([0.5]))
    o = edge[0] + np.array([0.0, 0.0, 3.0])
    h = all_hits(P, o[None], [[0, 0, -1.0]])
    roots = np.array([[1.0, 0.5, o[2] - edge[0, 2]]])
    assert covered(h, roots) == []


@pytest.mark.parametrize("cfg", CONFIGS[:3], ids=IDS[:3])
def test_ray_lying_in_planar_patch(cfg):
    P = flat_patch([0, 0, 0], [1, 0, 0], [0, 1, 0])
    h = all_hits(P, [[-0.5, 0.3, 0.0]], [[1.0, 0.0, 0.0]], cfg)
    # the whole segment y = 0.3, x in [0, 1] lies in the patch: results tile t in [0.5, 1.5]
    assert len(h) > 10
    assert h.t_in.min() <= 0.5 + 1e-6 and h.t_out.max() >= 1.5 - 1e-6
    order = np.argsort(h.t_in)
    gaps = h.t_in[order][1:] - np.maximum.accumulate(h.t_out[order])[:-1]
    assert gaps.max() <= 0.0
    assert np.all((h.v0 <= 0.3) & (0.3 <= h.v1))
    # about 2**D results: past max_results the pair is searched again, shallower, and counted
    if 2 ** cfg.max_depth > cfg.max_results:
        assert h.reduced[0] >= 1 and np.all(h.depth < cfg.max_depth)
        assert len(h) <= cfg.max_results
    else:
        assert h.reduced[0] == 0 and np.all(h.depth == cfg.max_depth)


@pytest.mark.parametrize("cfg", CONFIGS[:3], ids=IDS[:3])
def test_rays_through_corners_and_edges(cfg):
    P = bulged_patch(np.random.default_rng(2), bulge=0.2)
    pts = []
    for u, v in [(0, 0), (1, 0), (0, 1), (1, 1), (0.5, 0), (0, 0.5), (1, 0.25), (0.75, 1), (0.5, 0.5)]:
        pts.append(evaluate(P, np.array([float(u)]), np.array([float(v)]))[0][0])
    pts = np.array(pts)
    o = pts + np.array([0.2, -0.1, 2.0])
    d = pts - o
    h = all_hits(P, o, d, cfg)
    for r, (u, v) in enumerate([(0, 0), (1, 0), (0, 1), (1, 1), (0.5, 0), (0, 0.5), (1, 0.25), (0.75, 1), (0.5, 0.5)]):
        t = np.linalg.norm(d[r])
        assert covered(h, [(u, v, t)], ray=r) == [], (u, v)


@pytest.mark.parametrize("axis", range(3))
@pytest.mark.parametrize("frame", ["ray", "world"])
def test_axis_parallel_directions(axis, frame):
    rng = np.random.default_rng(axis)
    # patch normal along `axis`
    P = bulged_patch(rng, bulge=0.3) @ np.roll(np.eye(3), axis + 1, axis=1)
    d = np.zeros((50, 3))
    d[:, axis] = -1.0
    o = rng.uniform(0.1, 0.9, (50, 3))
    o[:, axis] = 5.0
    h = all_hits(P, o, d, KernelConfig(frame=frame))
    assert np.all(np.isfinite(h.t_in)) and np.all(np.isfinite(h.normal))
    for r in range(50):
        roots = ray_patch_roots(P, o[r], d[r])
        assert covered(h, roots, ray=r) == []
    assert len(np.unique(h.ray)) > 20


def test_degenerate_patches():
    # a collapsed edge (sphere pole): all P[0, j] equal
    P = bulged_patch(bulge=0.5)
    P[0, :] = P[0, 0]
    o = np.array([[0.0, 0.0, 2.0], [0.4, 0.5, 2.0]])
    o[0] = P[0, 0] + [0.0, 0.0, 2.0]
    h = all_hits(P, o, [[0, 0, -1.0], [0, 0, -1.0]])
    for r in range(2):
        assert covered(h, ray_patch_roots(P, o[r], [0, 0, -1.0]), ray=r) == []
    assert np.any(h.ray == 0)
    assert np.all(np.isfinite(h.normal))
    # the ray through the pole touches ~2**D subpatches: searched again shallower
    assert h.reduced[0] >= 1 and h.reduced[1] == 0
    # all 16 points equal: a ray through the point finds it at once (the box is below the
    # quantization step), zero normal, no NaN
    Q = np.tile([1.0, 2.0, 3.0], (4, 4, 1))
    hq = all_hits(Q, [[1.0, 2.0, 0.0], [1.0, 2.5, 0.0]], [[0, 0, 1.0], [0, 0, 1.0]])
    assert np.any(hq.ray == 0) and not np.any(hq.ray == 1)
    assert np.all(hq.depth == 1) and hq.subdivisions[0] == 1
    assert np.all(np.abs(hq.t[hq.ray == 0] - 3.0) < 1e-6)
    assert np.all(np.isfinite(hq.normal))
    # a flat bilinear patch (twisted quadrilateral in a plane)
    B = flat_patch([0, 0, 0], [1, 0.2, 0], [0.1, 1, 0])
    hb = all_hits(B, [[0.5, 0.5, 1.0]], [[0, 0, -1.0]])
    assert len(hb) >= 1 and np.allclose(hb.t, 1.0, atol=1e-6)


@pytest.mark.parametrize("frame", ["ray", "world"])
def test_origin_inside_box(frame):
    P = bulged_patch(bulge=0.8)
    o = np.array([[0.5, 0.5, 0.1], [0.2, 0.7, 0.05]])
    d = np.array([[0.0, 0.0, 1.0], [0.1, -0.2, 1.0]])
    h = all_hits(P, o, d, KernelConfig(frame=frame))
    for r in range(2):
        roots = ray_patch_roots(P, o[r], d[r])
        assert len(roots) == 1
        assert covered(h, roots, ray=r) == []
    # the reverse ray, from inside the box, goes away from the bulge above it
    hr = all_hits(P, o[:1], -d[:1], KernelConfig(frame=frame))
    assert len(ray_patch_roots(P, o[0], -d[0])) == 0
    assert len(hr) == 0


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 1.0, 1e3, 1e6])
@pytest.mark.parametrize("offset", [0.0, 1e6])
def test_scales_and_far_from_origin(scale, offset):
    rng = np.random.default_rng(13)
    P0 = bulged_patch(rng, bulge=0.4)
    shift = np.array([offset, -0.5 * offset, 0.25 * offset]) * scale
    P = P0 * scale + shift
    o0 = np.column_stack([rng.uniform(0.1, 0.9, 20), rng.uniform(0.1, 0.9, 20), np.full(20, 3.0)])
    d = np.tile([0.05, -0.02, -1.0], (20, 1))
    h = all_hits(P, o0 * scale + shift, d)
    assert len(h) > 0
    for r in range(20):
        roots = ray_patch_roots(P0, o0[r], d[r])
        roots[:, 2] *= scale
        assert covered(h, roots, ray=r) == []
        # the same relative accuracy at every scale: result centres within 2**-20
        for u, v, t in roots:
            sel = (h.ray == r) & (h.u0 <= u) & (u <= h.u1) & (h.v0 <= v) & (v <= h.v1)
            assert np.abs(h.t[sel] - t).max() <= 2.0 ** -20 * scale


def test_l12_against_l24():
    rng = np.random.default_rng(17)
    P = bulged_patch(rng, bulge=0.6)
    o = np.column_stack([rng.uniform(0.1, 0.9, 100), rng.uniform(0.1, 0.9, 100), np.full(100, 3.0)])
    d = np.tile([0.03, 0.07, -1.0], (100, 1))
    h12 = all_hits(P, o, d, KernelConfig(bits=12))
    h24 = all_hits(P, o, d, KernelConfig(bits=24))
    assert np.all(h12.depth == 9) and np.all(h24.depth == 21)
    err12, err24 = [], []
    for r in range(100):
        roots = ray_patch_roots(P, o[r], d[r])
        if len(roots) == 0:
            continue
        for hh, err in ((h12, err12), (h24, err24)):
            sel = hh.ray == r
            err.append(np.abs(hh.t[sel][:, None] - roots[:, 2][None]).min())
    # L=24 is about 2**12 times more accurate than L=12
    assert len(err24) > 50
    assert max(err24) < 1e-5 and max(err12) < 1e-2
    assert np.median(err12) > 100 * np.median(err24)
    assert h12.subdivisions.sum() < h24.subdivisions.sum()


# ---------------------------------------------------------------------------------------
# Interface


def test_bad_input_raises_valueerror():
    P = bulged_patch()
    o = [[0.5, 0.5, 1.0]]
    d = [[0, 0, -1.0]]
    with pytest.raises(ValueError, match="shape"):
        all_hits(np.zeros((2, 4, 3, 3)), o, d)
    with pytest.raises(ValueError, match="NaN"):
        bad = P.copy()
        bad[1, 1, 1] = np.nan
        all_hits(bad, o, d)
    with pytest.raises(ValueError, match="NaN or inf"):
        all_hits(P, [[np.inf, 0, 0]], d)
    with pytest.raises(ValueError, match="zero"):
        all_hits(P, o, [[0, 0, 0.0]])
    # beyond the float64 range the host arithmetic needs (tolerances.COORDINATE_MAX ...):
    # before the check these gave 1024 results per ray, a NaN t, an infinite t
    with pytest.raises(ValueError, match="control point coordinate"):
        all_hits(P * 1e154, np.array(o) * 1e154, d)
    with pytest.raises(ValueError, match="across"):
        all_hits(P * 1e-300, np.array(o) * 1e-300, d)
    with pytest.raises(ValueError, match="ray origin coordinate"):
        all_hits(P, [[0.5, 0.5, 1e300]], d)
    h = all_hits(P * 1e144, np.array(o) * 1e144, d)     # inside the range: as at scale 1
    assert len(h) == len(all_hits(P, o, d))
    with pytest.raises(ValueError, match="shape"):
        all_hits(P, [[0, 0]], [[0, 0]])
    with pytest.raises(ValueError, match="bits"):
        KernelConfig(bits=31)
    with pytest.raises(ValueError, match="bits"):
        KernelConfig(bits=7)
    with pytest.raises(ValueError, match="max_depth"):
        KernelConfig(max_depth=0)
    with pytest.raises(ValueError, match="max_depth"):
        KernelConfig(bits=12, max_depth=25)
    with pytest.raises(ValueError, match="mode"):
        KernelConfig(mode="first")
    with pytest.raises(ValueError, match="accuracy"):
        KernelConfig(accuracy=-1.0)
    with pytest.raises(ValueError, match="accuracy"):
        KernelConfig(accuracy=float("nan"))
    # (a helper's hunt, session 13) fewer than a depth-1 search's 4 results: the host's
    # shallower re-search never ended; complex and bool arrays were taken as numbers
    with pytest.raises(ValueError, match="max_results"):
        KernelConfig(max_results=3)
    with pytest.raises(ValueError, match="real"):
        all_hits(P + 0j, o, d)
    with pytest.raises(ValueError, match="real"):
        all_hits(P > 0.5, o, d)
    with pytest.raises(ValueError, match="real"):
        all_hits(P, np.array(o) > 0, d)


def test_flat_patch_at_the_result_limit_terminates():
    # A ray lying in a flat patch meets ~2**D subpatches; with the fewest results allowed
    # the pair is searched shallower, 4 levels at a time, down to a depth whose results
    # fit (at depth 1 at most 4 do), and returns
    P = np.zeros((1, 4, 4, 3))
    u = np.linspace(0.0, 1.0, 4)
    P[0, :, :, 0] = u[:, None]
    P[0, :, :, 1] = u[None, :]
    h = all_hits(P, [[-1.0, 0.3, 0.0]], [[1.0, 0.0, 0.0]], KernelConfig(max_results=4))
    assert 1 <= len(h) <= 4 and h.reduced[0] >= 1


def test_bvh_of_other_patches_is_refused():
    from solidray.allhits import build_bvh
    P = np.concatenate([bulged_patch()[None], bulged_patch()[None] + 5.0])
    o, d = [[0.5, 0.5, 1.0]], [[0, 0, -1.0]]
    # (as many patches, other boxes: it culled the wrong pairs, 7634 rows for 10340)
    with pytest.raises(ValueError, match="different patch set"):
        all_hits(P, o, d, bvh=build_bvh(P[::-1]))
    with pytest.raises(ValueError, match="Bvh"):
        all_hits(P, o, d, bvh="x")
    assert len(all_hits(P, o, d, bvh=build_bvh(P))) == len(all_hits(P, o, d))


def test_deterministic_across_threads_and_chunks():
    rng = np.random.default_rng(19)
    P = np.stack([bulged_patch(rng, bulge=0.5) + [i, 0, 0] for i in range(5)])
    o = np.column_stack([rng.uniform(0, 5, 700), rng.uniform(0, 1, 700), np.full(700, 2.0)])
    d = np.column_stack([rng.normal(scale=0.1, size=700), rng.normal(scale=0.1, size=700), -np.ones(700)])
    a = all_hits(P, o, d, threads=1, chunk=700)
    b = all_hits(P, o, d, threads=2, chunk=37)
    for f in ("ray", "patch", "u0", "v0", "t_in", "t_out", "depth", "normal", "nodes"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert np.all(np.diff(a.ray) >= 0)
    same = np.diff(a.ray) == 0
    assert np.all(np.diff(a.t_in)[same] >= 0)


def test_thread_counts_are_checked():
    from solidray.allhits import THREADS_MAX
    P, o, d = bulged_patch()[None], [[0.5, 0.5, 1.0]], [[0, 0, -1.0]]
    for bad, words in [(0, "positive"), (True, "positive"), (1.5, "positive"),
                       (THREADS_MAX + 1, "at most")]:
        with pytest.raises(ValueError, match=words):
            all_hits(P, o, d, threads=bad)
    assert len(all_hits(P, o, d, threads=THREADS_MAX)) == len(all_hits(P, o, d, threads=1))


def test_direction_length_does_not_matter():
    P = bulged_patch(bulge=0.5)
    o = [[0.4, 0.6, 2.0]]
    a = all_hits(P, o, [[0.1, 0.0, -1.0]])
    b = all_hits(P, o, [[1e-200, 0.0, -1e-199]])
    c = all_hits(P, o, [[1e200, 0.0, -1e201]])
    np.testing.assert_array_equal(a.t_in, b.t_in)
    np.testing.assert_array_equal(a.t_in, c.t_in)


# ---------------------------------------------------------------------------------------
# The eight-lane search against the chip's own one-subpatch-at-a-time search


def test_simd_split_matches_split_grid():
    from numba import njit

    from solidray.kernel._simd import LANES, split_extents

    from solidray.kernel import NARROW_DATAPATH_BITS, WIDE_DATAPATH_BITS

    split = njit(lambda qv, gv, kb: split_extents(qv, gv, kb))
    rng = np.random.default_rng(23)
    # each datapath's whole range (on the 31-bit one sums of two reach 2**32 - 2: the 32-bit
    # lanes wrap), and control points at its top, where every sum does
    cases = [(bits, dt, top) for bits, dt in ((NARROW_DATAPATH_BITS, np.int32),
                                              (WIDE_DATAPATH_BITS, np.int64))
             for top in (2 ** bits, 2 ** 30, 7, -1)]
    for bits, dt, top in cases:
        if top > 0:
            q = rng.integers(0, top, size=(LANES, 3, 4, 4), dtype=np.int64)
        else:
            q = 2 ** bits - 1 - rng.integers(0, 4, size=(LANES, 3, 4, 4), dtype=np.int64)
        qv = np.ascontiguousarray(q.reshape(LANES, 48).T.astype(dt))
        gv = np.zeros((147, LANES), dt)
        kb = np.zeros((24, LANES), dt)
        split(qv, gv, kb)
        g = np.empty((3, 7, 7), np.int64)
        h = np.empty((7, 4), np.int64)
        for lane in range(LANES):
            split_grid(q[lane], g, h)
            np.testing.assert_array_equal(gv[:, lane], g.ravel())
            for k in range(4):
                a, b = divmod(k, 2)
                quad = g[:, 3 * a:3 * a + 4, 3 * b:3 * b + 4].reshape(3, 16)
                np.testing.assert_array_equal(kb[6 * k:6 * k + 6:2, lane], quad.min(axis=1))
                np.testing.assert_array_equal(kb[6 * k + 1:6 * k + 6:2, lane], quad.max(axis=1))


def _one_at_a_time(P, o, d, cfg):
    """Reference: the chip's scalar search (_chip.intersect_pair) for every culled pair."""
    from solidray.allhits import _cull, build_bvh, check_patches, check_rays
    from solidray.kernel._chip import intersect_pair, workspace

    cp = check_patches(P)
    o, d = check_rays(o, d)
    t = build_bvh(cp)
    pr, pp = _cull(cp, *t.cull_arrays(), o, d, 0, o.shape[0])
    ws = workspace(cfg.max_depth)
    acc = 0.0 if cfg.accuracy is None else cfg.accuracy
    rows, counts = [], np.zeros((o.shape[0], 4), np.int64)
    for r, p in zip(pr, pp):
        depth = cfg.max_depth
        while True:
            res_i = np.empty((cfg.max_results, 3), np.int64)
            res_f = np.empty((cfg.max_results, 5))
            n, nodes, subs = intersect_pair(cp[p], o[r], d[r], cfg.frame == "world", cfg.bits,
                                            cfg.guard_bits, depth, min(cfg.stage_length, depth),
                                            cfg.stages, acc, False, ws, res_i, res_f,
                                            cfg.max_nodes)
            counts[r, :2] += (nodes, subs)
            if n <= cfg.max_results:
                break
            depth = max(1, depth - 4)
            counts[r, 3] += 1
        counts[r, 2] += n
        for y in range(n):
            size = 2.0 ** -res_i[y, 2]
            rows.append((r, res_f[y, 0], p, res_i[y, 0] * size, res_i[y, 1] * size,
                         res_i[y, 2], res_f[y, 1], *res_f[y, 2:5]))
    rows.sort(key=lambda x: x[:6])
    return np.array(rows).reshape(-1, 10), counts, len(pr)


def _assert_is_the_chips_search(h, P, o, d, cfg, at_least):
    """all_hits' results and counters are _one_at_a_time's, bit for bit."""
    ref, counts, pairs = _one_at_a_time(P, o, d, cfg)
    assert len(h) == ref.shape[0] > at_least
    got = np.column_stack([h.ray, h.t_in, h.patch, h.u0, h.v0, h.depth, h.t_out, h.normal])
    np.testing.assert_array_equal(got, ref)
    for c, f in enumerate(("nodes", "subdivisions", "results", "reduced")):
        np.testing.assert_array_equal(getattr(h, f), counts[:, c])
    assert h.pairs == pairs


@pytest.mark.parametrize("cfg", CONFIGS + [KernelConfig(accuracy=1e-3),
                                           KernelConfig(bits=16, max_depth=30),
                                           KernelConfig(bits=30), KernelConfig(max_depth=24)],
                         ids=IDS + ["L24-accuracy", "L16-D30", "L30-wide", "L24-D24-wide"])
def test_lane_search_is_the_chips_search_bit_for_bit(cfg):
    # Random patches, rays from outside and from inside the boxes, axis-parallel rays
    rng = np.random.default_rng(29)
    P = np.concatenate([np.stack([bulged_patch(rng, bulge=0.7) for _ in range(3)]),
                        rng.normal(size=(3, 4, 4, 3))])
    o = np.concatenate([rng.normal(size=(60, 3)) * 3, rng.uniform(0, 1, size=(20, 3))])
    d = rng.normal(size=(80, 3))
    d[::7] = [0.0, 0.0, -1.0]
    d[3::11] = [1.0, 0.0, 0.0]
    _assert_is_the_chips_search(all_hits(P, o, d, cfg), P, o, d, cfg, 100)


@pytest.mark.parametrize("frame", ["ray", "world"])
def test_lane_result_tables_regrow_mid_search_with_the_same_bits(frame):
    """Rays lying in a planar patch at depth 9 give ~2**9 results each, far past the lanes'
    first result tables (4 rows per pair): the loop returns to grow them and resumes, and
    every result and counter is still the chip's per-pair search, bit for bit."""
    P = np.stack([flat_patch([0, 0, 0], [1, 0, 0], [0, 1, 0]),
                  bulged_patch(np.random.default_rng(3), bulge=0.4)])
    o = np.array([[-0.5, 0.3, 0.0], [-0.5, 0.7, 0.0], [0.4, 0.6, 3.0], [1.5, 0.45, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.1, -0.05, -1.0], [-1.0, 0.0, 0.0]])
    cfg = KernelConfig(frame=frame, max_depth=9)
    h = all_hits(P, o, d, cfg, threads=1)
    assert np.bincount(h.ray).max() > 4 * 8      # a step's worth of rows, many times over
    _assert_is_the_chips_search(h, P, o, d, cfg, 1000)


@pytest.mark.parametrize("frame", ["ray", "world"])
def test_shared_direction_prescales_each_patch_once_with_the_same_bits(frame):
    """Parallel rays (a mass-properties grid) take each patch's prescale from a per-call
    cache (the prescale depends on the patch and the direction only): the results and
    counts are the chip's per-pair search, bit for bit."""
    rng = np.random.default_rng(31)
    P = np.concatenate([np.stack([bulged_patch(rng, bulge=0.7) @ random_rotation(rng).T
                                  + rng.normal(scale=0.3, size=3) for _ in range(5)]),
                        rng.normal(size=(2, 4, 4, 3))])
    d = np.array([0.31, -0.52, 0.79])
    targets = np.concatenate([evaluate(P[k], rng.uniform(0, 1, 30), rng.uniform(0, 1, 30))[0]
                              for k in range(P.shape[0])])
    o = targets - 4.0 * d / np.linalg.norm(d)
    dd = np.repeat(d[None], o.shape[0], axis=0)
    cfg = KernelConfig(frame=frame, max_depth=14)
    _assert_is_the_chips_search(all_hits(P, o, dd, cfg, threads=1, chunk=64), P, o, dd, cfg,
                                300)


def test_shared_direction_is_detected_bit_for_bit_and_caches_per_patch():
    """all_hits takes the cached path for parallel rays only (rows equal as bits), and the
    cached search_pairs is the per-pair one, on pairs that revisit patches in any order."""
    from solidray.allhits import _shared_direction, check_rays
    from solidray.kernel._lanes import lane_workspace, search_pairs

    d = np.repeat([[0.3, -0.5, 0.8]], 5, axis=0)
    assert _shared_direction(d)
    d2 = d.copy()
    d2[3, 0] = np.nextafter(d2[3, 0], 1.0)
    z = np.array([[0.0, 0.6, 0.8], [-0.0, 0.6, 0.8]])
    assert not _shared_direction(d2) and not _shared_direction(z)
    assert not _shared_direction(np.zeros((0, 3)))
    rng = np.random.default_rng(37)
    P = np.stack([bulged_patch(rng, bulge=0.6) @ random_rotation(rng).T for _ in range(4)])
    o = rng.uniform(-0.5, 0.5, (300, 3)) - 3.0 * d[0]
    o, dd = check_rays(o, np.repeat(d[:1], 300, axis=0))
    pair_patch = rng.integers(0, 4, 1200)
    pair_ray = rng.integers(0, 300, 1200)
    cfg = KernelConfig(max_depth=12)
    out = [search_pairs(P, pair_patch, pair_ray, o, dd, False, cfg.bits, cfg.guard_bits,
                        cfg.max_depth, cfg.stage_length, cfg.stages, 0.0, cfg.max_results,
                        cfg.max_nodes, *lane_workspace(cfg), sh) for sh in (False, True)]
    assert out[0][0].shape[0] > 100
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)


def test_datapath_width_keeps_the_truncations_within_half_a_step():
    """The 31-bit datapath (32-bit lanes) where D levels of truncation, 3 D grid units,
    stay within half an L-bit step; the 48-bit one elsewhere.  At L = 30 the narrow one
    would leave one guard bit: boxes padded by ~40 steps, ~80x the results per crossing."""
    from solidray.kernel import NARROW_DATAPATH_BITS, WIDE_DATAPATH_BITS

    for bits, depth, width in ((24, 21, NARROW_DATAPATH_BITS), (24, 22, WIDE_DATAPATH_BITS),
                               (12, 9, NARROW_DATAPATH_BITS), (30, 27, WIDE_DATAPATH_BITS),
                               (8, 16, NARROW_DATAPATH_BITS)):
        cfg = KernelConfig(bits=bits, max_depth=depth)
        assert cfg.datapath == width and cfg.guard_bits == width - bits
        assert width == WIDE_DATAPATH_BITS or 6 * depth <= 2 ** cfg.guard_bits
    # results per crossing stay few at L = 30 (one crossing per ray, as bench/kernel.py)
    rng = np.random.default_rng(41)
    P = bulged_patch(rng, bulge=0.4)
    uv = rng.uniform(0.1, 0.9, (200, 2))
    S, Su, Sv = evaluate(P, uv[:, 0], uv[:, 1])
    n = np.cross(Su, Sv)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = all_hits(P, S + 2.0 * n, -n, KernelConfig(bits=30))
    assert (h.results >= 1).all() and h.results.mean() < 4


def _assert_first_ray_reduced_as_the_chip_does(P, o, d, cfg):
    """all_hits searched ray 0's pair again shallower and ray 1's not, with the rows and
    counters of the chip's one-at-a-time search."""
    h = all_hits(P, o, d, cfg)
    ref, counts, _ = _one_at_a_time(P, o, d, cfg)
    assert h.reduced[0] > 0 and h.reduced[1] == 0
    got = np.column_stack([h.ray, h.t_in, h.patch, h.u0, h.v0, h.depth, h.t_out, h.normal])
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(h.nodes, counts[:, 0])
    np.testing.assert_array_equal(h.reduced, counts[:, 3])


def test_lane_search_hands_overflowing_pairs_to_the_chips_search():
    # A ray in a planar patch meets ~2**D subpatches: past max_results the pair is searched
    # again shallower, exactly as the scalar search does it
    P = flat_patch([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    o = [[-0.5, 0.3, 0.0], [0.3, 0.3, 1.0]]
    d = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
    cfg = KernelConfig(max_depth=12, max_results=64)
    _assert_first_ray_reduced_as_the_chip_does(P, o, d, cfg)


def _octant():
    """The usual bicubic octant of a unit sphere, pole at (0, 0, 1): row u = 0 collapsed."""
    k = 0.5523
    prof = [(0.0, 1.0), (k, 1.0), (1.0, k), (1.0, 0.0)]      # (r, z), pole to equator
    lon = [(1.0, 0.0), (1.0, k), (k, 1.0), (0.0, 1.0)]
    return np.array([[[r * lx, r * ly, z] for (lx, ly) in lon] for (r, z) in prof])


@pytest.mark.parametrize("mode", ["all", "nearest"])
def test_a_search_past_its_box_budget_goes_shallower(mode):
    # (a helper's fuzzing, session 20) a ray beside a sphere's pole passes within the
    # padding of every subpatch along the collapsed row: L = 30, D = 27 tested 1.8e8
    # boxes (15 s) for one ray; a ray parallel to a patch collapsed onto a line, 2**-14 of
    # its size off it, in the world frame, ~6e9 (hours).  Past max_nodes the pair is
    # searched 4 levels shallower, counted in `reduced`, and still finds its intersection
    P = _octant()
    delta = 16 * 2.0 ** -30
    o = np.array([[0.6 * delta, 0.8 * delta, 2.0]])
    d = np.array([[0.0, 0.0, -1.0]])
    roots = ray_patch_roots(P, o[0], d[0])
    assert len(roots) == 1
    u, v, t = roots[0]
    cfg = KernelConfig(bits=30, max_depth=27, mode=mode, max_nodes=2 ** 16)
    h = all_hits(P, o, d, cfg)
    assert h.reduced[0] >= 1 and len(h) >= 1
    # each try stops within a subdivision (4 boxes) of the budget
    assert h.nodes[0] <= (h.reduced[0] + 1) * (2 ** 16 + 4)
    inside = (h.t_in <= t) & (t <= h.t_out)
    if mode == "all":
        inside &= (h.u0 <= u) & (u <= h.u1) & (h.v0 <= v) & (v <= h.v1)
    # (nearest mode: one of the subpatches at the pole, each of which holds the point, at
    # another v)
    assert inside.any()
    # under the default budget the same search runs to the full depth
    full = all_hits(P, o, d, KernelConfig(bits=30, max_depth=27, mode=mode))
    assert full.nodes[0] > 2 ** 16


def test_lane_search_hands_pairs_past_the_box_budget_to_the_chips_search():
    # A ray parallel to a patch collapsed onto a line, beside it, in the world frame: the
    # lanes abandon the pair at max_nodes and the scalar search, shallower each time, gives
    # the same rows and counters as the chip's one-at-a-time search
    i = np.arange(4.0)
    P = ((i[:, None] + i[None, :])[:, :, None] * np.ones(3))[None]
    h_off = 2.0 ** -14
    o = [[-1.0, -1.0 + h_off, -1.0 - h_off], [0.0, 9.0, 0.0]]   # (the second: far off)
    d = [[1.0, 1.0, 1.0], [1.0, 0.0, 0.0]]
    cfg = KernelConfig(frame="world", max_nodes=2 ** 12)
    _assert_first_ray_reduced_as_the_chip_does(P, o, d, cfg)
    with pytest.raises(ValueError, match="max_nodes"):
        KernelConfig(max_nodes=100)


# ---------------------------------------------------------------------------------------
# The ray frame turned to fit the patch


def test_align_frame_turns_about_the_ray_only():
    from solidray.kernel._chip import align_frame, ray_frame
    rng = np.random.default_rng(11)
    for _ in range(200):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        F = np.empty((3, 3))
        ray_frame(d[None], 0, F)
        cps = rng.normal(size=(1, 4, 4, 3))
        align_frame(cps, 0, F)
        assert np.array_equal(F[2], d)                        # the ray stays the third axis
        np.testing.assert_allclose(F @ F.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(F) > 0                          # right-handed
        # e1 lies along a projected side of the corner parallelogram (u or v)
        P = cps[0]
        sides = [(P[3, 0] - P[0, 0]) + (P[3, 3] - P[0, 3]), (P[0, 3] - P[0, 0]) + (P[3, 3] - P[3, 0])]
        proj = [s - (s @ d) * d for s in sides]
        along = [np.linalg.norm(np.cross(F[0], p)) / np.linalg.norm(p) for p in proj]
        assert min(along) < 1e-12
    # a patch whose projection is degenerate leaves the frame as it was
    F = np.empty((3, 3))
    d = np.array([0.3, -0.4, 0.5])
    d /= np.linalg.norm(d)
    ray_frame(d[None], 0, F)
    F0 = F.copy()
    align_frame(np.ones((1, 4, 4, 3)), 0, F)
    assert np.array_equal(F, F0)


def test_frame_turn_keeps_slanted_planar_hits():
    # A flat patch seen at 80 degrees from its normal, rays along z: every true
    # intersection is in some result, and the turned rectangles keep the results few
    rng = np.random.default_rng(12)
    c, s = np.cos(np.radians(80.0)), np.sin(np.radians(80.0))
    u_axis = np.array([1.0, 0.0, 0.0])
    v_axis = np.array([0.0, c, s])              # the patch plane's normal is 80 deg from z
    R = random_rotation(rng)
    R = R if np.linalg.det(R) > 0 else -R
    g = np.linspace(0.0, 1.0, 4)
    P = (g[:, None, None] * u_axis + g[None, :, None] * v_axis) @ R.T
    d = np.array([0.0, 0.0, 1.0]) @ R.T
    uv = rng.uniform(0.05, 0.95, size=(300, 2))
    pts = uv[:, :1] * (u_axis @ R.T) + uv[:, 1:] * (v_axis @ R.T)
    o = pts - 3.0 * d
    D = np.tile(d, (300, 1))
    h = all_hits(P[None], o, D, KernelConfig(max_depth=12))
    for k in range(300):
        m = h.ray == k
        assert m.any()
        inside = ((h.u0[m] <= uv[k, 0] + 1e-12) & (uv[k, 0] <= h.u1[m] + 1e-12)
                  & (h.v0[m] <= uv[k, 1] + 1e-12) & (uv[k, 1] <= h.v1[m] + 1e-12)
                  & (h.t_in[m] <= 3.0 + 1e-9) & (3.0 - 1e-9 <= h.t_out[m]))
        assert inside.any()
    assert len(h.ray) / 300 < 3.0


# ---------------------------------------------------------------------------------------
# Culling of parallel rays by the patches' projected control-point hulls


def test_hull_culling_of_parallel_rays_keeps_every_true_intersection():
    """A BVH built for one direction culls pairs whose ray line misses the patch's
    projected control-point hull.  Every true intersection is still found, the results are
    a subset of the unculled ones, and a dropped pair never had a true intersection."""
    from solidray.allhits import build_bvh

    rng = np.random.default_rng(11)
    patches = []
    for k in range(8):
        R = random_rotation(rng)
        patches.append(bulged_patch(rng, bulge=rng.uniform(-0.8, 0.8)) @ R.T
                       + rng.normal(scale=0.6, size=3))
    # A planar patch containing the direction (projects to a segment: never culled) and a
    # collapsed one (all points equal)
    d = np.array([0.3, -0.5, 0.8])
    d /= np.linalg.norm(d)
    side = np.cross(d, [1.0, 0.0, 0.0])
    patches.append(flat_patch(np.array([0.1, 0.2, -0.3]), side, d))
    patches.append(np.full((4, 4, 3), 0.25))
    P = np.array(patches)
    # Rays along d through points of the patches (and their corners), and at random
    pts = [evaluate(P[k], rng.uniform(0, 1, 12), rng.uniform(0, 1, 12))[0] for k in range(8)]
    pts.append(evaluate(P[8], rng.uniform(0, 1, 6), np.full(6, 0.5))[0])
    pts.append(P[:, [0, 0, 3, 3], [0, 3, 0, 3]].reshape(-1, 3))
    pts.append(rng.uniform(-2.0, 2.0, (60, 3)))
    target = np.concatenate(pts)
    o = target - 5.0 * d
    dd = np.broadcast_to(d, o.shape)
    cfg = KernelConfig(max_depth=12)
    plain = all_hits(P, o, dd, cfg, bvh=build_bvh(P))
    hull = all_hits(P, o, dd, cfg, bvh=build_bvh(P, direction=d))
    assert hull.pairs < plain.pairs   # the culling is not vacuous
    key = lambda h: set(zip(h.ray.tolist(), h.patch.tolist(), h.u0.tolist(), h.v0.tolist(),
                            h.depth.tolist(), h.t_in.tolist()))
    kept, every = key(hull), key(plain)
    assert kept <= every
    n_roots = 0
    for r in range(o.shape[0]):
        for p in range(P.shape[0]):
            if ray_misses_hull_box(P[p], o[r], d):
                continue    # no root to look for
            roots = ray_patch_roots(P[p], o[r], d)
            # (the rays lying in the planar patch meet a whole segment of it, which the
            # chip covers only in part, culled or not: covered() holds them to the plain
            # run's results)
            missed = covered(plain, roots, ray=r, patch=p)
            n_roots += len(roots) - len(missed)
            assert covered(hull, roots, ray=r, patch=p) == missed, (r, p, roots)
    assert n_roots >= 100
    # what the culling dropped had no true intersection: the pairs themselves, from the
    # culling step, not only those that had results
    from solidray.allhits import _cull, check_rays
    oc, dc = check_rays(o, dd)
    pairs = {}
    for name, tree in (("plain", build_bvh(P)), ("hull", build_bvh(P, direction=d))):
        pr, pp = _cull(P, *tree.cull_arrays(), oc, dc, 0, oc.shape[0])
        pairs[name] = set(zip(pr.tolist(), pp.tolist()))
    assert pairs["hull"] <= pairs["plain"]
    dropped = pairs["plain"] - pairs["hull"]
    assert len(dropped) == plain.pairs - hull.pairs > 0
    for r, p in sorted(dropped):
        assert len(ray_patch_roots(P[p], o[r], d)) == 0, (r, p)
    # a ray not along the direction is culled by the boxes only
    tilt = dd + [0.0, 1e-3, 0.0]
    a = all_hits(P, o, tilt, cfg, bvh=build_bvh(P))
    b = all_hits(P, o, tilt, cfg, bvh=build_bvh(P, direction=d))
    assert a.pairs == b.pairs and key(a) == key(b)


def test_check_rays_normalization_is_idempotent():
    """check_rays keeps a direction that is unit to rounding bit for bit, and its own
    output is such a direction: rays checked twice (grouping.spans, then all_hits) keep
    the exact direction a BVH's hull culling was built for."""
    from solidray.allhits import check_rays

    rng = np.random.default_rng(3)
    d = rng.normal(size=(20000, 3)) * 10.0 ** rng.uniform(-300, 300, (20000, 1))
    d[::7, 0] = 0.0
    d[1::11, 1:] = 0.0
    d[np.abs(d).max(axis=1) == 0.0] = 1.0
    o = np.zeros_like(d)
    _, d1 = check_rays(o, d)
    _, d2 = check_rays(o, d1)
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_allclose(np.linalg.norm(d1, axis=1), 1.0, rtol=4e-16)
    # a unit vector computed elsewhere (np.linalg.norm) is kept exactly
    u = rng.normal(size=(100, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    np.testing.assert_array_equal(check_rays(o[:100], u)[1], u)
    # a direction far from unit length is still normalized
    _, d3 = check_rays(o[:1], np.array([[0.0, 3.0, 4.0]]))
    np.testing.assert_array_equal(d3, [[0.0, 0.6, 0.8]])


def test_hull_bins_list_every_patch_whose_hull_test_passes():
    """The bin of a plane point lists every patch whose hull test (_in_hull) it passes:
    points on and a few ulps around the hulls' vertices and edges, and the corners of
    their padded rectangles, for patches of very different sizes and one far from the
    grid's origin.  The bins are built from the rectangles with the operations that bin
    a ray's point, so none is missed by rounding."""
    from solidray.allhits import _in_hull, build_bvh

    rng = np.random.default_rng(17)
    patches = []
    for k in range(40):
        scale = 10.0 ** rng.uniform(-4, 0)
        patches.append(bulged_patch(rng, bulge=rng.uniform(-0.8, 0.8)) @ random_rotation(rng).T
                       * scale + rng.normal(scale=0.5, size=3) + (1e3 if k == 0 else 0.0))
    P = np.array(patches)
    d = np.array([0.3, -0.5, 0.8])
    tree = build_bvh(P, direction=d)
    _, axes, centre, hx, hn, hr, glo, per, nb, starts, items = tree.hulls
    pts = []
    for p in range(P.shape[0]):
        v = hx[p, :hn[p] + 1]
        w = rng.uniform(0, 1, (hn[p], 1))
        pts += [v[:-1], v[:-1] + w * (v[1:] - v[:-1]), hr[p, [[0, 1], [2, 3], [0, 3], [2, 1]]]]
    base = np.concatenate(pts)
    ulp = np.spacing(np.abs(base))
    cand = [base + s * ulp * np.array(ax) for s in (-3, -1, 1, 3) for ax in ((1, 0), (0, 1))]
    cand = np.concatenate([base] + cand + [base * (1 + 4e-16 * rng.standard_normal(base.shape))])
    checked = 0
    for pa, pb in cand:
        fa, fb = (pa - glo[0]) * per[0], (pb - glo[1]) * per[1]
        if not (fa >= 0 and fb >= 0 and fa < nb[0] and fb < nb[1]):
            continue    # off the grid: such a point takes the BVH
        b = int(fa) * nb[1] + int(fb)
        listed = set(items[starts[b]:starts[b + 1]].tolist())
        for p in range(P.shape[0]):
            if _in_hull(hx, hn, hr, p, pa, pb):
                assert p in listed, (pa, pb, p)
                checked += 1
    assert checked > 1000


def test_hull_culling_takes_rays_checked_twice():
    """Rays along a BVH's hull direction that went through check_rays first (as
    grouping.spans passes them on) are culled by the hulls, not by the boxes alone."""
    from solidray.allhits import build_bvh, check_rays
    from solidray.massprops import DIRECTION

    rng = np.random.default_rng(5)
    P = np.array([bulged_patch(rng, bulge=0.6) @ random_rotation(rng).T
                  + rng.normal(scale=0.5, size=3) for _ in range(12)])
    d = DIRECTION / np.linalg.norm(DIRECTION)
    target = rng.uniform(-1.5, 1.5, (400, 3))
    o, dc = check_rays(target - 5.0 * d, np.broadcast_to(d, target.shape))
    cfg = KernelConfig(max_depth=8)
    hull = all_hits(P, o, dc, cfg, bvh=build_bvh(P, direction=d))
    plain = all_hits(P, o, dc, cfg, bvh=build_bvh(P))
    assert hull.pairs < plain.pairs
