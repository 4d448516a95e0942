"""Benchmark of the chip kernel: time, nodes and subdivisions per ray/patch intersection,
against the paper's chip estimates and a plain float64 numba search; error against run
time over (L, D); all-hits throughput on one and two threads; a profile of the pieces.
Prints Markdown; not a test.

    python bench/kernel.py [--repeats 7] [--rays 4000] [--throughput-rays 40000]

An *intersection* is a ray/patch pair that hits.  Every ray here is built through a known
point S(u*, v*) of one moderately curved (bulged, rotated) patch, at a random angle, and
kept only if an independent dense-seeded Newton search finds exactly that one root with
t >= 0: so every pair is one intersection, and per-intersection figures are totals over
the pairs divided by the number of pairs that hit.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numba
import numpy as np
from numba import njit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from solidray.allhits import all_hits  # noqa: E402
from solidray.kernel import KernelConfig  # noqa: E402
from solidray.kernel._chip import (  # noqa: E402
    intersect_pair, quadrant_tests, split_grid, workspace)
from solidray.kernel._lanes import lane_workspace, search_pairs  # noqa: E402
from solidray.kernel._simd import (  # noqa: E402
    CODE_ROWS, LANES, LP_ACC, LP_BOX, LP_INV, LP_OM, LP_PADHI, LP_PADLO, LP_ROWS, LS_PAIR,
    LS_ROWS, advance, quadrant_tests as lane_tests, quadrant_tests_ray as lane_tests_ray,
    split_extents, take_quadrants)

from _baseline import baseline_rays  # noqa: E402

JIT = dict(cache=True, nogil=True)
PAPER_US = {(12, 9): 15.0, (24, 21): 140.0}
TARGET_PER_S = 1e6
G_BITS = KernelConfig(bits=24).guard_bits  # the datapath's guard bits at L = 24
MAX_ANGLE = 60.0  # degrees between a ray and the surface normal where it crosses


# ---------------------------------------------------------------------------------------
# Scene and exact roots, independent of solidray


@njit(**JIT)
def _bern(t, b, db):
    s = 1.0 - t
    b[0] = s * s * s
    b[1] = 3.0 * t * s * s
    b[2] = 3.0 * t * t * s
    b[3] = t * t * t
    db[0] = -3.0 * s * s
    db[1] = 3.0 * s * s - 6.0 * t * s
    db[2] = 6.0 * t * s - 3.0 * t * t
    db[3] = 3.0 * t * t


@njit(**JIT)
def _eval(P, u, v, S, Su, Sv, bu, dbu, bv, dbv):
    _bern(u, bu, dbu)
    _bern(v, bv, dbv)
    for c in range(3):
        s = 0.0
        su = 0.0
        sv = 0.0
        for i in range(4):
            for j in range(4):
                p = P[i, j, c]
                s += bu[i] * bv[j] * p
                su += dbu[i] * bv[j] * p
                sv += bu[i] * dbv[j] * p
        S[c] = s
        Su[c] = su
        Sv[c] = sv


@njit(**JIT)
def _newton(P, o, d, u, v, t, iters):
    """Newton on F = S(u, v) - o - t d; returns (u, v, t, converged)."""
    S = np.empty(3)
    Su = np.empty(3)
    Sv = np.empty(3)
    b = np.empty((4, 4))
    A = np.empty((3, 3))
    for _ in range(iters):
        _eval(P, u, v, S, Su, Sv, b[0], b[1], b[2], b[3])
        F0 = S[0] - o[0] - t * d[0]
        F1 = S[1] - o[1] - t * d[1]
        F2 = S[2] - o[2] - t * d[2]
        for c in range(3):
            A[c, 0] = Su[c]
            A[c, 1] = Sv[c]
            A[c, 2] = -d[c]
        # Cramer's rule for A x = F
        det = (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
               - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
               + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))
        if det == 0.0:
            return u, v, t, False
        x0 = (F0 * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
              - A[0, 1] * (F1 * A[2, 2] - A[1, 2] * F2)
              + A[0, 2] * (F1 * A[2, 1] - A[1, 1] * F2)) / det
        x1 = (A[0, 0] * (F1 * A[2, 2] - A[1, 2] * F2)
              - F0 * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
              + A[0, 2] * (A[1, 0] * F2 - F1 * A[2, 0])) / det
        x2 = (A[0, 0] * (A[1, 1] * F2 - F1 * A[2, 1])
              - A[0, 1] * (A[1, 0] * F2 - F1 * A[2, 0])
              + F0 * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0])) / det
        u -= x0
        v -= x1
        t -= x2
        if abs(x0) < 1e-15 and abs(x1) < 1e-15 and abs(x2) < 1e-15:
            return u, v, t, True
        if not (abs(u) < 10.0 and abs(v) < 10.0 and abs(t) < 1e6):
            return u, v, t, False
    return u, v, t, False


@njit(**JIT)
def _refine(P, uv, dirs, t0, origins, exact, ok):
    """Rays o = S(u*, v*) - t0 d, and their root refined by Newton from (u*, v*, t0)."""
    S = np.empty(3)
    Su = np.empty(3)
    Sv = np.empty(3)
    b = np.empty((4, 4))
    for r in range(uv.shape[0]):
        _eval(P, uv[r, 0], uv[r, 1], S, Su, Sv, b[0], b[1], b[2], b[3])
        d = dirs[r]
        for c in range(3):
            origins[r, c] = S[c] - t0 * d[c]
        u, v, t, conv = _newton(P, origins[r], d, uv[r, 0], uv[r, 1], t0, 60)
        exact[r, 0] = u
        exact[r, 1] = v
        exact[r, 2] = t
        ok[r] = conv and 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0


def _single_crossing(o_loc, d_loc, bulge, t_exact):
    """True where the ray meets z = 9 bulge x(1-x) y(1-y) over [0,1]^2 only at t_exact.

    In its own frame the bulged patch is that height field exactly (x = u, y = v), so
    along the ray f(t) = z(t) - h(x(t), y(t)) is a quartic; every root of it, real or
    nearly real (|Im| < 0.05: a near-miss that grazes the surface), other than t_exact
    with (x, y) in a slightly grown square and t >= 0 disqualifies the ray."""
    ox, oy, oz = o_loc.T
    dx, dy, dz = d_loc.T
    # ascending coefficients of x(1-x) and y(1-y) in t
    A = np.stack([ox * (1 - ox), dx * (1 - 2 * ox), -dx * dx], 1)
    B = np.stack([oy * (1 - oy), dy * (1 - 2 * oy), -dy * dy], 1)
    AB = np.zeros((len(ox), 5))
    for i in range(3):
        for j in range(3):
            AB[:, i + j] += A[:, i] * B[:, j]
    f = -9.0 * bulge * AB
    f[:, 0] += oz
    f[:, 1] += dz
    # companion matrices of the monic quartic (leading coefficient f4 = -9 bulge dx^2 dy^2)
    lead = f[:, 4]
    good = np.abs(lead) > 1e-12
    n = len(ox)
    C = np.zeros((n, 4, 4))
    C[:, 1, 0] = C[:, 2, 1] = C[:, 3, 2] = 1.0
    safe = np.where(good, lead, 1.0)
    for k in range(4):
        C[:, k, 3] = -f[:, k] / safe
    roots = np.linalg.eigvals(C)
    t = roots.real
    x = ox[:, None] + t * dx[:, None]
    y = oy[:, None] + t * dy[:, None]
    near = ((np.abs(roots.imag) < 0.05) & (t >= -1e-6) & (x > -0.05) & (x < 1.05)
            & (y > -0.05) & (y < 1.05))
    other = near & (np.abs(roots - t_exact[:, None]) > 1e-6)
    return good & ~other.any(axis=1)


def bulged_patch(bulge=0.5):
    g = np.linspace(0.0, 1.0, 4)
    P = np.zeros((4, 4, 3))
    for i in range(4):
        for j in range(4):
            P[i, j] = [g[i], g[j], bulge * (1.0 if 0 < i < 3 and 0 < j < 3 else 0.0)]
    return P


def make_scene(n, seed, bulge=0.5):
    """n rays hitting one bulged, rotated patch exactly once; returns P, o, d, (u*, v*, t*)."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    shift = np.array([0.3, -0.2, 0.1])
    P = bulged_patch(bulge) @ q.T + shift
    outs = []
    have = 0
    while have < n:
        m = int(1.3 * (n - have)) + 16
        uv = rng.uniform(0.02, 0.98, size=(m, 2))
        # random directions within MAX_ANGLE of the surface normal at S(u*, v*), either side
        x, y = uv[:, 0], uv[:, 1]
        gx = 9.0 * bulge * (1 - 2 * x) * y * (1 - y)
        gy = 9.0 * bulge * (1 - 2 * y) * x * (1 - x)
        nrm = np.stack([-gx, -gy, np.ones(m)], 1) @ q.T
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        nrm *= rng.choice([-1.0, 1.0], size=(m, 1))
        w = rng.normal(size=(m, 3))
        w -= (w * nrm).sum(1, keepdims=True) * nrm
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        ang = np.arccos(rng.uniform(np.cos(np.radians(MAX_ANGLE)), 1.0, size=(m, 1)))
        d = np.cos(ang) * nrm + np.sin(ang) * w
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.empty((m, 3))
        ex = np.empty((m, 3))
        ok = np.zeros(m, np.bool_)
        _refine(P, uv, d, 2.0, o, ex, ok)
        ok &= _single_crossing((o - shift) @ q, d @ q, bulge, ex[:, 2])
        outs.append((o[ok], d[ok], ex[ok]))
        have += int(ok.sum())
    o = np.concatenate([x[0] for x in outs])[:n]
    d = np.concatenate([x[1] for x in outs])[:n]
    ex = np.concatenate([x[2] for x in outs])[:n]
    return P, np.ascontiguousarray(o), np.ascontiguousarray(d), ex


def parallel_scene(P, n, seed):
    """n parallel rays along the patch's normal at its centre, through points S(u, v) with
    (u, v) uniform in [0.02, 0.98]^2, starting 2 patch sizes away (the bulged patch is a
    height field over its base plane, so each ray crosses it once): the mass-properties
    case, where every ray shares each patch's prescale."""
    rng = np.random.default_rng(seed)
    S, Su, Sv = np.empty(3), np.empty(3), np.empty(3)
    b = [np.empty(4) for _ in range(4)]
    _eval(P, 0.5, 0.5, S, Su, Sv, *b)
    d = -np.cross(Su, Sv)
    d /= np.linalg.norm(d)
    pts = np.empty((n, 3))
    for k, (u, v) in enumerate(rng.uniform(0.02, 0.98, size=(n, 2))):
        _eval(P, u, v, S, Su, Sv, *b)
        pts[k] = S
    return np.ascontiguousarray(pts - 2.0 * d), np.ascontiguousarray(np.repeat(d[None], n, 0))


# ---------------------------------------------------------------------------------------
# Drivers: one compiled loop over the rays, one patch


@njit(**JIT)
def kernel_rays(cp, origins, dirs, world, bits, guard, depth, stage_length, stages, out):
    """intersect_pair for every ray against cp; out (R, 3): results, nodes, subdivisions."""
    ws = workspace(depth)
    res_i = np.empty((1024, 3), np.int64)
    res_f = np.empty((1024, 5))
    for r in range(origins.shape[0]):
        n, nd, sb = intersect_pair(cp, origins[r], dirs[r], world, bits, guard, depth,
                                   stage_length, stages, 0.0, False, ws, res_i, res_f,
                                   2 ** 40)
        out[r, 0] = n
        out[r, 1] = nd
        out[r, 2] = sb


def side_by_side(fns, repeats):
    """Run the callables round-robin, ``repeats`` rounds (after one warm-up round).

    Returns (median seconds per callable, per-round times (repeats, n)): neighbours in a
    round ran under the same machine load, so ratios are taken round by round."""
    for f in fns:
        f()
    t = np.empty((repeats, len(fns)))
    for r in range(repeats):
        for i, f in enumerate(fns):
            t0 = time.perf_counter()
            f()
            t[r, i] = time.perf_counter() - t0
    return np.median(t, axis=0), t


def ratio(t, i, j):
    """Median over rounds of t[:, i] / t[:, j]."""
    return float(np.median(t[:, i] / t[:, j]))


def kernel_job(P, o, d, cfg, lanes=True):
    """Timed job and its counters: the eight-lane search (``search_pairs``, what all_hits
    runs) or, with ``lanes=False``, the chip's one-subpatch-at-a-time ``intersect_pair``."""
    out = np.zeros((o.shape[0], 3), np.int64)
    world = cfg.frame == "world"
    if lanes:
        pr = np.arange(o.shape[0])
        pp = np.zeros(o.shape[0], np.int64)
        cps = np.ascontiguousarray(P[None])

        def run():
            _, _, c, _ = search_pairs(cps, pp, pr, o, d, world, cfg.bits, cfg.guard_bits,
                                      cfg.max_depth, cfg.stage_length, cfg.stages, 0.0,
                                      cfg.max_results, cfg.max_nodes, *lane_workspace(cfg))
            out[:, 0] = c[:, 2]
            out[:, 1] = c[:, 0]
            out[:, 2] = c[:, 1]
    else:
        args = (P, o, d, world, cfg.bits, cfg.guard_bits, cfg.max_depth, cfg.stage_length,
                cfg.stages, out)

        def run():
            kernel_rays(*args)

    def stats():
        return dict(hit=int((out[:, 0] > 0).sum()), n=o.shape[0], nodes=int(out[:, 1].sum()),
                    subs=int(out[:, 2].sum()), res=int(out[:, 0].sum()))

    return run, stats


def baseline_job(P, o, d, depth, exact):
    out = np.zeros((o.shape[0], 6))

    def stats():
        hitm = out[:, 0] > 0
        hit = int(hitm.sum())
        n = np.maximum(out[:, 0], 1.0)
        # mean result centre per ray (the baseline keeps sums only): error of that centre
        et = np.abs(out[hitm, 3] / n[hitm] - exact[hitm, 2]).max() if hit else np.nan
        euv = max(np.abs(out[hitm, 4] / n[hitm] - exact[hitm, 0]).max(),
                  np.abs(out[hitm, 5] / n[hitm] - exact[hitm, 1]).max()) if hit else np.nan
        return dict(hit=hit, n=o.shape[0], nodes=int(out[:, 1].sum()),
                    subs=int(out[:, 2].sum()), res=int(out[:, 0].sum()), et=et, euv=euv)

    return (lambda: baseline_rays(P, o, d, depth, out)), stats


def errors(P, o, d, exact, cfg):
    h = all_hits(P[None], o, d, cfg, threads=1)
    r = h.ray
    et = np.abs(h.t - exact[r, 2])
    euv = np.maximum(np.abs(h.u - exact[r, 0]), np.abs(h.v - exact[r, 1]))
    # every true intersection must be inside some result's parameter box and t-interval
    inside = ((h.u0 <= exact[r, 0]) & (exact[r, 0] <= h.u1) & (h.v0 <= exact[r, 1])
              & (exact[r, 1] <= h.v1) & (h.t_in <= exact[r, 2]) & (exact[r, 2] <= h.t_out))
    covered = np.zeros(o.shape[0], bool)
    covered[r[inside]] = True
    per_t = np.zeros(o.shape[0])
    per_uv = np.zeros(o.shape[0])
    np.maximum.at(per_t, r, et)
    np.maximum.at(per_uv, r, euv)
    hit = np.zeros(o.shape[0], bool)
    hit[r] = True
    return (et.max(), float(np.median(per_t[hit])), euv.max(), float(np.median(per_uv[hit])),
            int((~covered).sum()))


# ---------------------------------------------------------------------------------------
# Profile of the pieces, in isolation


@njit(**JIT)
def prof_split(qpool, n):
    g = np.empty((3, 7, 7), np.int64)
    h = np.empty((7, 4), np.int64)
    acc = 0
    m = qpool.shape[0]
    for k in range(n):
        split_grid(qpool[k % m], g, h)
        acc += g[0, 3, 3] + g[2, 6, 1]
    return acc


@njit(**JIT)
def prof_boxes(gpool, stack_b, o, d, pad_hi, n):
    boxes = np.empty((4, 2, 3))
    tt = np.empty((4, 2))
    inv = np.empty(3)
    for c in range(3):
        inv[c] = 1.0 / d[c] if d[c] != 0.0 else 0.0
    u = 2.0 ** -53
    widen = 2.0 * (3.0 * u / (1.0 - 3.0 * u))
    acc = 0.0
    m = gpool.shape[0]
    for k in range(n):
        quadrant_tests(gpool[k % m], 3.0, pad_hi, stack_b, k % m, o, d, inv, widen, boxes, tt)
        for q in range(4):
            acc += tt[q, 1] - tt[q, 0]
    return acc


@njit(**JIT)
def prof_push(gpool, stack_q, n):
    # Copy one quadrant's 48 control points to a stack slot, as search() does per child
    acc = 0
    m = gpool.shape[0]
    s = stack_q.shape[0]
    for k in range(n):
        g = gpool[k % m]
        sp = k % s
        a = k & 1
        b = (k >> 1) & 1
        for c in range(3):
            for i in range(4):
                for j in range(4):
                    stack_q[sp, c, i, j] = g[c, 3 * a + i, 3 * b + j]
        acc += stack_q[sp, 1, 2, 2]
    return acc


@njit(**JIT)
def prof_lanes(n):
    """n steps of the eight-lane SIMD pieces on one realistic lane set (hot in L1), rays in
    the ray frame (inv = (0, 0, 1): the tests all_hits runs by default)."""
    rng_q = np.empty((48, LANES), np.int32)
    for y in range(48):
        for lane in range(LANES):
            rng_q[y, lane] = ((y * 7919 + lane * 104729) % (1 << 24)) << G_BITS
    qv = rng_q.copy()
    gv = np.zeros((147, LANES), np.int32)
    kb = np.zeros((24, LANES), np.int32)
    lp = np.zeros((LP_ROWS, LANES))
    lp[LP_BOX:LP_BOX + 3] = -1e30
    lp[LP_BOX + 3:LP_BOX + 6] = 1e30
    lp[LP_INV + 2] = 1.0
    lp[LP_OM] = 2.0 ** (23 + G_BITS)
    lp[LP_OM + 1] = 2.0 ** (23 + G_BITS)
    lp[LP_PADLO] = 3.0
    lp[LP_PADHI] = 3.0 + 2.0 ** G_BITS
    lp[LP_ACC] = 0.0
    bv = np.zeros((24, LANES))
    tv = np.zeros((8, LANES))
    code = np.zeros((CODE_ROWS, LANES), np.int64)
    ls = np.zeros((LS_ROWS, LANES), np.int64)
    ls[LS_PAIR] = 0
    sel = np.zeros(LANES, np.int64)
    acc = 0
    for k in range(n):
        split_extents(qv, gv, kb)
        lane_tests_ray(kb, lp, 1e-15, 2.0 ** G_BITS, bv, tv, code)
        advance(code, ls, lp, sel, 100, 3.0, True)
        take_quadrants(gv, sel, qv, bv, lp)
        acc += code[0, k % LANES]
        if k % 16 == 15:
            qv[:] = rng_q
            lp[LP_BOX:LP_BOX + 3] = -1e30
            lp[LP_BOX + 3:LP_BOX + 6] = 1e30
    return acc


def simd_instructions():
    """Instructions in the compiled eight-lane split and tests, per datapath width (counted
    in numba's assembly of one call each: what a lane-step executes, straight-line)."""
    out = {}
    for dt in (np.int32, np.int64):
        split = njit(lambda q, g, k: split_extents(q, g, k))
        tests = njit(lambda k, lp, w, s, b, t, c: lane_tests(k, lp, w, s, b, t, c))
        tests_ray = njit(lambda k, lp, w, s, b, t, c: lane_tests_ray(k, lp, w, s, b, t, c))
        split(np.zeros((48, LANES), dt), np.zeros((147, LANES), dt), np.zeros((24, LANES), dt))
        for f in (tests, tests_ray):
            f(np.zeros((24, LANES), dt), np.zeros((LP_ROWS, LANES)), 1e-15, 128.0,
              np.zeros((24, LANES)), np.zeros((8, LANES)), np.zeros((CODE_ROWS, LANES), np.int64))
        counts = []
        for f in (split, tests, tests_ray):
            asm = f.inspect_asm(f.signatures[0])
            counts.append(sum(1 for line in asm.splitlines()
                              if line.strip() and not line.strip().startswith((".", "#"))
                              and not line.strip().endswith(":")))
        out[np.dtype(dt).name] = counts
    return out


def profile_jobs(n=200_000):
    """Callables timing n calls of each piece on a pool of 256 realistic inputs."""
    rng = np.random.default_rng(5)
    m = 256
    L, G = 24, G_BITS
    qpool = (rng.integers(0, 1 << L, size=(m, 3, 4, 4)) << G).astype(np.int64)
    gpool = np.empty((m, 3, 7, 7), np.int64)
    h = np.empty((7, 4), np.int64)
    for k in range(m):
        split_grid(qpool[k], gpool[k], h)
    stack_b = np.zeros((m, 3, 3))
    stack_b[:, 0, :] = -1e30
    stack_b[:, 1, :] = 1e30
    o = np.array([0.3, 0.2, -1.0]) * 2.0 ** (L + G)
    d = np.array([0.1, 0.2, 1.0])
    d /= np.linalg.norm(d)
    stack_q = np.empty((64, 3, 4, 4), np.int64)
    return n, [lambda: prof_split(qpool, n), lambda: prof_boxes(gpool, stack_b, o, d, 5.0, n),
               lambda: prof_push(gpool, stack_q, n)]


# ---------------------------------------------------------------------------------------


def machine():
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    fl = set(line.split(":", 1)[1].split())
                    flags = " ".join(x for x in ("avx2", "avx512f", "avx512vl") if x in fl)
                    break
    except OSError:
        pass
    return cpu, flags


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--rays", type=int, default=4000, help="rays for per-intersection timing")
    ap.add_argument("--throughput-rays", type=int, default=40000)
    args = ap.parse_args(argv)
    rep = max(5, args.repeats)
    t_start = time.perf_counter()

    P, o, d, exact = make_scene(max(args.rays, args.throughput_rays), seed=11)
    ot, dt_, ext = o[:args.rays], d[:args.rays], exact[:args.rays]
    cpu, flags = machine()
    print("# solidray kernel benchmark\n")
    print(f"- machine: {cpu}, {os.cpu_count()} logical cores ({flags}); Python "
          f"{platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, "
          f"NUMBA_SLP_VECTORIZE={os.environ.get('NUMBA_SLP_VECTORIZE', 'unset (off)')}")
    print(f"- timings: median of {rep} repeats after a warm-up (compile) run; machine is shared, "
          f"so ratios are taken from runs side by side in this process")
    print(f"- scene: one bulged patch (bulge 0.5 x size 1, rotated), {args.rays} rays for the "
          f"per-intersection tables, {args.throughput_rays} for throughput; each ray through a "
          f"random point S(u*, v*) at a random angle (<= {MAX_ANGLE:g} deg off the surface normal there), "
          f"kept only when it meets the patch exactly once")
    print("- **intersection** = a ray/patch pair that hits (here every pair: one crossing each); "
          "per-intersection = total over all pairs / pairs that hit. One crossing gives several "
          "result subpatches (neighbours), counted in 'results/int'.")
    print("- kernel = `intersect_pair` (prescale + search, config defaults: frame='ray', "
          "stages=1, mode='all') in a compiled loop over the rays, one thread\n")

    # 1. kernel vs paper vs baseline -------------------------------------------------------
    print("## Per intersection: kernel vs the paper's chip vs plain float64 numba\n")
    print("All eight runs round-robin, so 'baseline/ours' is the median over rounds of the "
          "ratio of neighbouring runs.  'kernel' is the eight-lane search that all_hits runs; "
          "'one at a time' is the chip's own scalar search (`intersect_pair`), which gives "
          "the same results and counts bit for bit.\n")
    print("| L | D | code | µs/int | nodes/int | subdiv/int | results/int | ns/node | "
          "ns/subdiv | paper µs | paper/ours | baseline/ours |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    jobs = []
    names = ("kernel (ray frame)", "kernel (world frame)", "one at a time (ray frame)",
             "float64 baseline")
    nj = len(names)
    for L, D in ((12, 9), (24, 21)):
        jobs.append(kernel_job(P, ot, dt_, KernelConfig(bits=L, max_depth=D)))
        jobs.append(kernel_job(P, ot, dt_, KernelConfig(bits=L, max_depth=D, frame="world")))
        jobs.append(kernel_job(P, ot, dt_, KernelConfig(bits=L, max_depth=D), lanes=False))
        jobs.append(baseline_job(P, ot, dt_, D, ext))
    med, t = side_by_side([j[0] for j in jobs], rep)
    for x, (L, D) in enumerate(((12, 9), (24, 21))):
        for y, name in enumerate(names):
            i = nj * x + y
            st = jobs[i][1]()
            us = med[i] / st["hit"] * 1e6
            paper = PAPER_US[(L, D)]
            bo = jobs[nj * x + nj - 1][1]()
            # per-intersection ratio: time ratio corrected for hit counts (equal here)
            rb = ratio(t, nj * x + nj - 1, i) * st["hit"] / bo["hit"]
            print(f"| {L} | {D} | {name} | {us:.2f} | {st['nodes'] / st['hit']:.1f} | "
                  f"{st['subs'] / st['hit']:.1f} | {st['res'] / st['hit']:.2f} | "
                  f"{med[i] / st['nodes'] * 1e9:.0f} | {med[i] / st['subs'] * 1e9:.0f} | "
                  f"{paper:g} | {paper / us:.1f} | {rb:.2f} |")
            if st["hit"] != st["n"]:
                print(f"|  |  | ({name}: {st['hit']} of {st['n']} pairs hit) | | | | | | | | | |")
    for x, (L, D) in enumerate(((12, 9), (24, 21))):
        print(f"\nL={L}, D={D}: eight lanes are {ratio(t, nj * x + 2, nj * x):.2f}x faster than "
              f"one at a time (median of per-round ratios)")
    print("\nbaseline = bench/_baseline.py: world-axis box of the control points, slab test, "
          "explicit stack, de Casteljau in float64, depth D, no padding (it may lose hits). "
          "The paper's figures are its chip estimates (20 MHz serial NMOS, stages N = 2 and 3); "
          "the kernel here runs stages=1.\n")

    # 2. error vs run time --------------------------------------------------------------
    print("## Error of the result centres against the exact intersection, vs run time\n")
    print("Exact (u*, v*, t*) by float64 Newton from the construction point, steps < 1e-15. "
          "'max' is the largest error over all results of all rays, 'median' the median over "
          "rays of each ray's largest; patch size ~1, so t errors are in patch-size units. "
          "'missed' counts true intersections outside every result's (u, v) box and "
          "[t_in, t_out] (must be 0). All rows round-robin.\n")
    print("| L | D | µs/int | nodes/int | subdiv/int | results/int | max t err | median t err | "
          "max (u,v) err | median (u,v) err | 2^-D | missed |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    sweep = [(12, 9), (16, 13), (20, 17), (24, 21), (30, 27),
             (24, 9), (24, 13), (24, 17), (24, 24), (24, 27)]
    jobs = [kernel_job(P, ot, dt_, KernelConfig(bits=L, max_depth=D)) for L, D in sweep]
    jobs.append(baseline_job(P, ot, dt_, 21, ext))
    med, t = side_by_side([j[0] for j in jobs], rep)
    for i, (L, D) in enumerate(sweep):
        st = jobs[i][1]()
        e = errors(P, ot, dt_, ext, KernelConfig(bits=L, max_depth=D))
        print(f"| {L} | {D} | {med[i] / st['hit'] * 1e6:.2f} | {st['nodes'] / st['hit']:.1f} | "
              f"{st['subs'] / st['hit']:.1f} | {st['res'] / st['hit']:.2f} | {e[0]:.1e} | "
              f"{e[1]:.1e} | {e[2]:.1e} | {e[3]:.1e} | {2.0 ** -D:.1e} | {e[4]} |")
    b = jobs[-1][1]()
    print(f"| float64 baseline | 21 | {med[-1] / b['hit'] * 1e6:.2f} | "
          f"{b['nodes'] / b['hit']:.1f} | {b['subs'] / b['hit']:.1f} | "
          f"{b['res'] / b['hit']:.2f} | {b['et']:.1e} (of the mean centre) | | "
          f"{b['euv']:.1e} (of the mean centre) | | {2.0 ** -21:.1e} | "
          f"{b['n'] - b['hit']} rays with no result |")

    # 3. throughput ---------------------------------------------------------------------
    print("\n## Throughput: `all_hits`, L=24, D=21, one patch (includes BVH culling, prescale, "
          "gathering and sorting)\n")
    cfg = KernelConfig(bits=24, max_depth=21)
    P1 = P[None]
    box = {}
    scenes = {"random directions": (o, d), "parallel": parallel_scene(P, o.shape[0], 9)}

    def go(th, name):
        def f():
            box[th, name] = all_hits(P1, *scenes[name], cfg, threads=th)
        return f

    jobs = [(th, name) for name in scenes for th in (2, 1)]
    med, t = side_by_side([go(*j) for j in jobs], rep)
    print("| scene | threads | rays | intersections | s (median) | intersections/s | target/s | "
          "measured/target |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for i, (th, name) in enumerate(jobs):
        nint = int((box[th, name].results > 0).sum())
        print(f"| {name} | {th} | {o.shape[0]} | {nint} | {med[i]:.3f} | {nint / med[i]:.3g} | "
              f"{TARGET_PER_S:.0e} | {nint / med[i] / TARGET_PER_S:.3f} |")
    print(f"\n2-thread / 1-thread speed-up (median of per-round ratios): random "
          f"{ratio(t, 1, 0):.2f}, parallel {ratio(t, 3, 2):.2f}. The machine is shared with "
          f"other jobs, which caps the 2-thread figure.  'parallel': every ray along the "
          f"patch's normal at its centre (the mass-properties case: each patch is prescaled "
          f"once per call, kernel/_lanes._setup_pairs).")

    # 4. profile ------------------------------------------------------------------------
    print("\n## Profile: the pieces of one subdivision, in isolation (L=24 datapath)\n")
    n, pjobs = profile_jobs()
    kj = kernel_job(P, ot, dt_, cfg, lanes=False)
    k1 = kernel_job(P, ot, dt_, KernelConfig(bits=24, max_depth=1), lanes=False)
    med, t = side_by_side([kj[0], k1[0]] + pjobs, rep)
    print("The chip's one-subpatch-at-a-time search (`intersect_pair`):\n")
    st = kj[1]()
    st1 = k1[1]()
    per_sub = med[0] / st["subs"]
    kids = (st["subs"] - st["hit"]) / st["subs"]  # children pushed per subdivision
    per_pair = med[1] / st1["n"]
    print("| piece | ns each | per subdivision | ns per subdivision | share of kernel |")
    print("|---|---:|---:|---:|---:|")
    rest = 1.0
    rows = (("`split_grid` (one quadrant split)", med[2] / n, 1.0, ratio(t, 2, 0) / n),
            ("`quadrant_tests` (4 quadrants)", med[3] / n, 1.0, ratio(t, 3, 0) / n),
            ("push one child (48 int64 copy, as in `search`)", med[4] / n, kids,
             ratio(t, 4, 0) / n))
    for name, t1, cnt, share in rows:
        sh = share * cnt * st["subs"]
        print(f"| {name} | {t1 * 1e9:.1f} | {cnt:.2f} | {t1 * cnt * 1e9:.1f} | {sh:.0%} |")
        rest -= sh
    fsh = ratio(t, 1, 0) * st["hit"] / st1["n"]
    print(f"| per-pair fixed cost: a D=1 run (frame, prescale, pad table, root box, 1 split, "
          f"<= 4 results) | {per_pair * 1e9:.0f} | {st['hit'] / st['subs']:.3f} | "
          f"{per_pair * st['hit'] / st['subs'] * 1e9:.1f} | {fsh:.0%} |")
    rest -= fsh
    print(f"| rest (pops, termination tests, results, normals, loop, cache misses) | | | "
          f"{rest * per_sub * 1e9:.1f} | {rest:.0%} |")
    print(f"| **whole kernel, L=24 D=21** | | | **{per_sub * 1e9:.1f}** | 100% |")
    print(f"\nShares are medians of per-round ratios to the whole kernel; children pushed per "
          f"subdivision: {kids:.2f}; the isolated pieces run hot in L1 on a pool of 256 inputs.")

    print("\nThe eight-lane search (`search_pairs`, what all_hits runs), per lane-step (one "
          "subdivision):\n")
    lj = kernel_job(P, ot, dt_, cfg)
    l1 = kernel_job(P, ot, dt_, KernelConfig(bits=24, max_depth=1))
    nl = 50_000
    med, t = side_by_side([lj[0], l1[0], lambda: prof_lanes(nl)], rep)
    st = lj[1]()
    st1 = l1[1]()
    per_sub = med[0] / st["subs"]
    simd = med[2] / (nl * LANES)
    fixed = med[1] / st1["n"] * st["hit"] / st["subs"]
    print("| piece | ns per subdivision | share |")
    print("|---|---:|---:|")
    print(f"| SIMD: `split_extents` + `quadrant_tests_ray` + `advance` + `take_quadrants`, "
          f"8 lanes, hot loop | {simd * 1e9:.1f} | {simd / per_sub:.0%} |")
    print(f"| per-pair fixed cost (a D=1 run: frame, prescale, root box, results) | "
          f"{fixed * 1e9:.1f} | {fixed / per_sub:.0%} |")
    rest = per_sub - simd - fixed
    print(f"| rest (scalar lane work: results, normals, pushes, pops, branches) | "
          f"{rest * 1e9:.1f} | {rest / per_sub:.0%} |")
    print(f"| **whole eight-lane kernel, L=24 D=21** | **{per_sub * 1e9:.1f}** | 100% |")
    ins = simd_instructions()
    print("\nInstructions per eight-lane step (compiled assembly): "
          + "; ".join(f"{k} lanes ({'31' if k == 'int32' else '48'}-bit datapath): split_extents "
                      f"{v[0]}, quadrant_tests {v[1]} (world frame) / {v[2]} (ray frame)"
                      for k, v in ins.items()) + ".")
    print(f"\ntotal benchmark wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
