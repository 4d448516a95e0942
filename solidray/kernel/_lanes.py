"""All-intersections search of many ray/patch pairs, eight subpatches at a time.

The chip's depth-first search (:func:`solidray.kernel._chip.search`) runs one subpatch at a
time.  Here eight independent searches run side by side, one per SIMD lane: every step
splits the eight current subpatches at once (:func:`_simd.split_extents`), then each lane
tests its four quadrants exactly as :func:`_chip.quadrant_tests` does, reports results,
continues with its first surviving quadrant (:func:`_simd.take_quadrants`), pushes the
others on its own stack, pops when it has none, and takes the next pair when its stack is
empty.  The arithmetic is the chip's, lane for lane; only the order in which subpatches are
visited differs, so a pair gives the same set of results, and the same node and
subdivision counts, as :func:`_chip.intersect_pair` in all mode.

A pair whose results would exceed ``max_results``, or that tests more than ``max_nodes``
boxes, is abandoned here and flagged, so that
the host searches it again with :func:`_chip.intersect_pair`, which knows how to cut its
depth; nothing of it is reported from here.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .config import NARROW_DATAPATH_BITS
from ._chip import (CALL, JIT, corner_cross, grown, inverse_direction, pad_table,
                    patch_in_chip, ray_in_chip, root_entry_box, slab_widen, world_unit)
from ._simd import (CODE_DESCEND, CODE_FIRST, CODE_RESULTS, CODE_ROWS, LANES,
                    LP_ACC, LP_BOX, LP_INV, LP_LEAF, LP_OM, LP_PADHI, LP_PADLO, LP_ROWS,
                    LS_DEPTH, LS_IU, LS_IV, LS_PAIR, LS_ROWS, LS_SUBS, advance,
                    lowest_lane, quadrant_tests, quadrant_tests_ray, split_extents,
                    take_quadrants)

# Per-pair parameters the results need, columns of the (n_pairs, _NP) float table (what the
# tests need is in the lane's rows of ``lp``)
_UNIT = 0      # grid units per world unit
_TENTRY = 1    # t of the entry point, grid units
_FRAME = 2     # 2..10: chip axes in world coordinates, rows
_NP = 11

# Rows of a split grid (147, 8) holding quadrant k's control points, in q's row order
_QUAD_ROWS = np.array([[49 * c + 7 * (3 * (k // 2) + i) + 3 * (k % 2) + j
                        for c in range(3) for i in range(4) for j in range(4)]
                       for k in range(4)], np.int64)


@njit(**CALL)
def _setup_pairs(cps, pair_patch, pair_ray, origins, dirs, world_frame, bits, guard, accuracy,
                 depth_pad, max_depth, widen, shared, pair_slot, hit, plp, pq, pf, q, p, m, o,
                 d, inv, om, root, frame, c_m, c_f, c_s, c_e):
    """Prescale every pair, as :func:`_chip.intersect_pair` and the start of ``search``,
    before the lanes start.

    Per pair x: ``hit[x]`` whether its ray meets the root box; then its lane's test
    parameters in ``plp[x]`` (the rows of ``lp``: origin moved to the entry point,
    1/direction, padding, accuracy, the padded root box, the leaf flag), its control
    points in row ``pair_slot[x]`` of ``pq`` (as ``qv``'s column) and the results' row
    ``pf[x]`` (see the column constants).  ``q, p, m, o, d, inv, om, root, frame`` are
    scratch.

    With ``shared`` (every ray has the same direction, bit for bit) a patch's prescale
    (:func:`_chip.patch_in_chip`, which depends on the patch and the direction only) is
    computed once, at its slot ``pair_slot[x]`` (one per patch) of ``pq``, ``c_m`` (S, 3),
    ``c_f`` (S, 3, 3) and ``c_s`` (S, 3: unit, far, skew; unit 0 while the slot is empty):
    the same bits as computing it for every pair.  Otherwise ``pair_slot[x]`` is x.  Either
    way ``c_e`` (S, 6) keeps the slot's control-point extent (lo then hi, as floats, exact),
    from which :func:`_chip.root_entry_box` builds each pair's root box (30-40 ns a pair
    less than :func:`_chip.root_entry` taking the extent of the 48 points again).

    The set-up runs here, all pairs in one loop, and a lane only copies a pair's: numba
    passes an array to a compiled call as its fields, and a call of thirty arrays costs
    200-270 ns more than one of one (numba 0.68.1, ``bench/call_cost.py``).  Setting up each
    pair from the lanes' loop through two such calls made a pair at D = 1 cost 440-520 ns,
    now 256-300 ns (mass-properties rays of plate_many_holes).
    """
    for x in range(pair_patch.shape[0]):
        k = pair_patch[x]
        r = pair_ray[x]
        sl = pair_slot[x]
        if shared and c_s[sl, 0] != 0.0:
            for c in range(3):
                m[c] = c_m[sl, c]
                for b in range(3):
                    frame[c, b] = c_f[sl, c, b]
            unit = c_s[sl, 0]
            far = c_s[sl, 1]
            skew = c_s[sl, 2]
        else:
            unit, far, skew = patch_in_chip(cps, k, dirs, r, world_frame, bits, guard, q, p,
                                            m, frame)
            for c in range(3):
                lo = q[c, 0, 0]
                hi = lo
                for i in range(4):
                    for j in range(4):
                        pq[sl, 16 * c + 4 * i + j] = q[c, i, j]
                        lo = min(lo, q[c, i, j])
                        hi = max(hi, q[c, i, j])
                c_e[sl, c] = float(lo)
                c_e[sl, 3 + c] = float(hi)
            if shared:
                for c in range(3):
                    c_m[sl, c] = m[c]
                    for b in range(3):
                        c_f[sl, c, b] = frame[c, b]
                c_s[sl, 0] = unit
                c_s[sl, 1] = far
                c_s[sl, 2] = skew
        pre, acc_grid = ray_in_chip(cps, k, origins, dirs, r, world_frame, accuracy, m, unit,
                                    far, skew, frame, o, d)
        inverse_direction(d, inv)
        # Root box and the entry point (search(): pad_hi[0] = pre + depth_pad[0])
        for c in range(3):
            root[0, c] = c_e[sl, c]
            root[1, c] = c_e[sl, 3 + c]
        t_in, t_out, move_pad = root_entry_box(o, d, inv, pre, pre + depth_pad[0], widen, root,
                                               om)
        if t_in > t_out:
            continue
        hit[x] = True
        for c in range(3):
            plp[x, LP_OM + c] = om[c]
            plp[x, LP_INV + c] = inv[c]
            plp[x, LP_BOX + c] = root[0, c]
            plp[x, LP_BOX + 3 + c] = root[1, c]
        plp[x, LP_PADLO] = pre + move_pad
        plp[x, LP_PADHI] = (pre + move_pad) + depth_pad[1]
        plp[x, LP_ACC] = acc_grid
        plp[x, LP_LEAF] = 1.0 if max_depth <= 1 else 0.0
        pf[x, _UNIT] = unit
        pf[x, _TENTRY] = t_in
        for a in range(3):
            for b in range(3):
                pf[x, _FRAME + 3 * a + b] = frame[a, b]


@njit(**CALL)
def _lane_normal(g, lane, a, b, pf, x, out):
    """:func:`_chip.corner_normal` of quadrant (a, b) of one lane of a split grid (pair x)."""
    r00 = 7 * (3 * a) + 3 * b
    r03 = r00 + 3
    r30 = r00 + 21
    r33 = r00 + 24
    n0, n1, n2 = corner_cross(
        g[r00, lane], g[49 + r00, lane], g[98 + r00, lane],
        g[r03, lane], g[49 + r03, lane], g[98 + r03, lane],
        g[r30, lane], g[49 + r30, lane], g[98 + r30, lane],
        g[r33, lane], g[49 + r33, lane], g[98 + r33, lane])
    f = _FRAME
    world_unit(n0, n1, n2, pf[x, f], pf[x, f + 1], pf[x, f + 2], pf[x, f + 3], pf[x, f + 4],
               pf[x, f + 5], pf[x, f + 6], pf[x, f + 7], pf[x, f + 8], out)


@njit(**CALL)
def _take_pair(lane, next_pair, hit, plp, pq, pair_slot, counts, qv, ls, lp):
    """Load the next pair whose root box the ray meets into ``lane`` (its set-up from
    :func:`_setup_pairs`); return the pair cursor.

    Pairs whose root box the ray misses count one node and are done.  ``ls[LS_PAIR, lane]``
    is left at -1 (the lane idle) when no pair is left.
    """
    ls[LS_PAIR, lane] = -1
    n_pairs = hit.shape[0]
    while next_pair < n_pairs:
        x = next_pair
        next_pair += 1
        counts[x, 0] = 1
        if hit[x]:
            for y in range(LP_ROWS):
                lp[y, lane] = plp[x, y]
            sl = pair_slot[x]
            for y in range(48):
                qv[y, lane] = pq[sl, y]
            ls[LS_PAIR, lane] = x
            ls[LS_DEPTH, lane] = 0
            ls[LS_IU, lane] = 0
            ls[LS_IV, lane] = 0
            ls[LS_SUBS, lane] = 0
            return next_pair
    return next_pair


@njit(**CALL)
def _steps(world_frame, guard, max_depth, max_results, max_nodes, stages, depth_pad, store,
           widen, step, pad_step, fast_ok, qv, gv, kb, st_q, st_m, st_b, st_n, lp, bv, tv,
           code, sel, ls, counts, overflow, pf, res_i, res_f, nrm, hit, plp, pq, pair_slot,
           next_pair, active, n_res):
    """The main loop of :func:`search_pairs`, from its state (the arrays, ``next_pair``,
    ``active``, ``n_res``; ``active`` -1 on the first call: load a pair into every lane
    first), until every lane is idle or the result tables ``res_i, res_f`` could not take
    another step's results (at most 4 per lane); returns ``(next_pair, active, n_res)``.

    Without numba's runtime (``CALL``): a call from a function that has it passes every
    array argument as a new reference, and the per-pair call of :func:`_take_pair` (then 25
    arrays) cost 50 atomic reference counts per pair; here none.  (Without them a call
    still passes each array as its fields: the set-up now runs before, in
    :func:`_setup_pairs`, and a lane takes a pair through a call of eight arrays.)
    """
    W = LANES
    u = 2.0 ** -53
    if active < 0:
        # The first call: a pair into every lane
        active = 0
        for lane in range(W):
            next_pair = _take_pair(lane, next_pair, hit, plp, pq, pair_slot, counts, qv, ls,
                                   lp)
            if ls[LS_PAIR, lane] >= 0:
                active += 1
    cap = res_i.shape[0]
    while active > 0:
        if n_res + 4 * W > cap:
            break  # the caller grows the result tables and calls again
        # Split all eight current subpatches, test their quadrants, and move the lanes on
        # the common path one level down, at once
        split_extents(qv, gv, kb)
        if world_frame:
            quadrant_tests(kb, lp, widen, step, bv, tv, code)
        else:
            # every ray along the chip's third axis (_chip.ray_in_chip)
            quadrant_tests_ray(kb, lp, widen, step, bv, tv, code)
        slow = advance(code, ls, lp, sel, max_depth - 1, pad_step, fast_ok)
        idle = slow  # slow lanes that will pop or take a new pair
        todo = slow
        while todo != 0:
            lane = lowest_lane(todo)
            todo &= todo - 1
            x = ls[LS_PAIR, lane]
            cd = ls[LS_DEPTH, lane] + 1
            iu = ls[LS_IU, lane]
            iv = ls[LS_IV, lane]
            nk = code[CODE_DESCEND, lane]
            if 1 + 4 * ls[LS_SUBS, lane] > max_nodes:
                overflow[x] = True   # past the box budget: the host searches it shallower
            if code[CODE_RESULTS, lane] > 0 and not overflow[x]:
                for k in range(4):
                    if code[k, lane] != 2:
                        continue
                    # A result: world t rounded outwards, normal from the corners
                    counts[x, 2] += 1
                    if counts[x, 2] > max_results:
                        overflow[x] = True
                        break
                    a = k // 2
                    b = k % 2
                    unit = pf[x, _UNIT]
                    sa = pf[x, _TENTRY] + tv[2 * k, lane]
                    sb = pf[x, _TENTRY] + tv[2 * k + 1, lane]
                    _lane_normal(gv, lane, a, b, pf, x, nrm)
                    res_i[n_res, 0] = x
                    res_i[n_res, 1] = 2 * iu + a
                    res_i[n_res, 2] = 2 * iv + b
                    res_i[n_res, 3] = cd
                    res_f[n_res, 0] = (sa - abs(sa) * 2.0 * u) / unit
                    res_f[n_res, 1] = (sb + abs(sb) * 2.0 * u) / unit
                    res_f[n_res, 2] = nrm[0]
                    res_f[n_res, 3] = nrm[1]
                    res_f[n_res, 4] = nrm[2]
                    n_res += 1
            if overflow[x]:
                # abandoned: its stack dropped, the lane takes the next pair
                nk = 0
                st_n[lane] = 0
            if nk == 0:
                continue  # pops, or takes a new pair, once the others have moved on
            # Go on with the first quadrant (take_quadrants loads it); push the others
            k0 = code[CODE_FIRST, lane]
            trunc = store[cd]
            for k in range(k0 + 1, 4):
                if code[k, lane] != 1:
                    continue
                a = k // 2
                b = k % 2
                s = st_n[lane]
                for y in range(48):
                    v = gv[_QUAD_ROWS[k, y], lane]
                    if trunc:
                        # A stage boundary: stored back in L bits
                        v = (v >> guard) << guard
                    st_q[lane, s, y] = v
                for z in range(6):
                    st_b[lane, s, z] = bv[6 * k + z, lane]
                st_m[lane, s, 0] = cd
                st_m[lane, s, 1] = 2 * iu + a
                st_m[lane, s, 2] = 2 * iv + b
                st_n[lane] = s + 1
            idle &= ~(np.int64(1) << lane)
            sel[lane] = k0
            ls[LS_DEPTH, lane] = cd
            ls[LS_IU, lane] = 2 * iu + k0 // 2
            ls[LS_IV, lane] = 2 * iv + k0 % 2
            lp[LP_PADHI, lane] = lp[LP_PADLO, lane] + depth_pad[min(cd + 1, max_depth)]
            lp[LP_LEAF, lane] = 1.0 if cd + 1 >= max_depth else 0.0
        # Lanes going on with a quadrant load it, all at once
        take_quadrants(gv, sel, qv, bv, lp)
        while idle != 0:
            lane = lowest_lane(idle)
            idle &= idle - 1
            if st_n[lane] > 0:
                # Pop
                s = st_n[lane] - 1
                st_n[lane] = s
                for y in range(48):
                    qv[y, lane] = st_q[lane, s, y]
                for c in range(3):
                    ls[LS_DEPTH + c, lane] = st_m[lane, s, c]
                    lp[LP_BOX + c, lane] = st_b[lane, s, 2 * c]
                    lp[LP_BOX + 3 + c, lane] = st_b[lane, s, 2 * c + 1]
                dn = st_m[lane, s, 0] + 1
                lp[LP_PADHI, lane] = lp[LP_PADLO, lane] + depth_pad[min(dn, max_depth)]
                lp[LP_LEAF, lane] = 1.0 if dn >= max_depth else 0.0
                continue
            # This pair is done: count its subdivisions, take the next pair
            x = ls[LS_PAIR, lane]
            counts[x, 0] += 4 * ls[LS_SUBS, lane]
            counts[x, 1] += ls[LS_SUBS, lane]
            next_pair = _take_pair(lane, next_pair, hit, plp, pq, pair_slot, counts, qv, ls,
                                   lp)
            if ls[LS_PAIR, lane] < 0:
                active -= 1
        if stages > 1:
            for lane in range(W):
                if sel[lane] >= 0 and store[ls[LS_DEPTH, lane]]:
                    for y in range(48):
                        qv[y, lane] = (qv[y, lane] >> guard) << guard

    return next_pair, active, n_res


def lane_workspace(config):
    """The integer arrays of :func:`search_pairs` for a :class:`KernelConfig`: the lanes'
    control points ``qv (48, 8)``, split grids ``gv (147, 8)``, extents ``kb (24, 8)`` and
    stacks ``st_q (8, 3 D + 1, 48)``; int32 on the 31-bit datapath, int64 on the 48-bit
    one.  The stacks hold the full bound, 3 D + 1 entries per lane (each pop pushes at most
    three): arrays regrown in the loop would be reference-counted at every push."""
    dt = np.int32 if config.datapath == NARROW_DATAPATH_BITS else np.int64
    return (np.zeros((48, LANES), dt), np.zeros((147, LANES), dt), np.zeros((24, LANES), dt),
            np.empty((LANES, 3 * config.max_depth + 1, 48), dt))


@njit(**JIT)
def search_pairs(cps, pair_patch, pair_ray, origins, dirs, world_frame, bits, guard, max_depth,
                 stage_length, stages, accuracy, max_results, max_nodes, qv, gv, kb, st_q,
                 shared=False):
    """All-intersections search of every ray/patch pair, eight lanes at a time.

    Parameters
    ----------
    cps : (P, 4, 4, 3) float
    pair_patch, pair_ray : (n,) int
        The pairs, in the order their results are reported.
    origins, dirs : (R, 3) float
        World rays, unit directions.
    world_frame : bool
    bits, guard, max_depth, stage_length, stages : int
        As :class:`solidray.kernel.KernelConfig`.
    accuracy : float
        World-unit accuracy requirement, 0 for none.
    max_results : int
        A pair with more results is abandoned and flagged.
    max_nodes : int
        So is a pair that tests more boxes (``KernelConfig.max_nodes``).
    qv, gv, kb, st_q : int32 or int64 arrays
        The lanes' control points, split grids, extents and stacks
        (:func:`lane_workspace`): int32 on the 31-bit datapath, int64 on the 48-bit one.
    shared : bool
        Every ray has the same direction, bit for bit: each patch is prescaled once
        (:func:`_setup_pairs`), with the same results.

    Returns
    -------
    res_i : (k, 4) int
        Per result: pair, iu, iv, depth.
    res_f : (k, 5) float
        Per result: t_in, t_out (world), normal (3).
    counts : (n, 3) int
        Per pair: nodes, subdivisions, results.
    overflow : (n,) bool
        Pairs abandoned for exceeding ``max_results`` or ``max_nodes`` (their rows are not
        in ``res_*``).
    """
    if qv.itemsize == 4 and bits + guard > NARROW_DATAPATH_BITS:
        raise ValueError("int32 lanes need the 31-bit datapath (lane_workspace(config))")
    n_pairs = pair_patch.shape[0]
    W = LANES
    counts = np.zeros((n_pairs, 3), np.int64)
    overflow = np.zeros(n_pairs, np.bool_)
    pf = np.zeros((n_pairs, _NP))
    cap = max(64, 4 * n_pairs)
    res_i = np.empty((cap, 4), np.int64)
    res_f = np.empty((cap, 5))
    n_res = 0

    # The padding table of the rounding model, less the pair's own `pre` and move pad
    depth_pad = np.empty(max_depth + 1)
    store = np.zeros(max_depth + 1, np.bool_)
    pad_table(max_depth, guard, stage_length, stages, 0.0, depth_pad, store)
    u = 2.0 ** -53
    widen = slab_widen()
    step = float(np.int64(1) << guard)  # one L-bit step, grid units

    # The common path (one quadrant to go on with, no result) runs in `advance` when the
    # padding grows by the same step at every level (no stage stores)
    pad_step = depth_pad[1] - depth_pad[0] if max_depth >= 1 else 0.0
    fast_ok = stages == 1
    for dd in range(max_depth):
        if depth_pad[dd + 1] - depth_pad[dd] != pad_step:
            fast_ok = False

    # Lane state: current subpatch (SIMD layout), its split and tests, and bookkeeping
    lp = np.zeros((LP_ROWS, W))
    lp[LP_BOX + 3:LP_BOX + 6] = 1.0
    bv = np.zeros((24, W))
    tv = np.zeros((8, W))
    code = np.zeros((CODE_ROWS, W), np.int64)
    sel = np.full(W, -1, np.int64)
    ls = np.zeros((LS_ROWS, W), np.int64)
    ls[LS_PAIR] = -1
    s_cap = st_q.shape[1]
    st_m = np.empty((W, s_cap, 3), np.int64)
    st_b = np.empty((W, s_cap, 6))
    st_n = np.zeros(W, np.int64)
    # Scratch
    q = np.empty((3, 4, 4), np.int64)
    p = np.empty((4, 4, 3))
    m = np.empty(3)
    o = np.empty(3)
    d = np.empty(3)
    inv = np.empty(3)
    om = np.empty(3)
    root = np.empty((2, 3))
    frame = np.empty((3, 3))
    nrm = np.empty(3)
    # Per-patch prescales for a shared direction: a slot per distinct patch of these pairs
    # (by sorting them: the work does not grow with the whole patch set); else a slot per
    # pair
    pair_slot = np.arange(n_pairs)
    n_slots = n_pairs
    if shared and n_pairs > 0:
        n_slots = 0
        by_patch = np.argsort(pair_patch)
        for y in range(n_pairs):
            if y > 0 and pair_patch[by_patch[y]] != pair_patch[by_patch[y - 1]]:
                n_slots += 1
            pair_slot[by_patch[y]] = n_slots
        n_slots += 1
    n_cache = n_slots if shared else 0
    c_m = np.empty((n_cache, 3))
    c_f = np.empty((n_cache, 3, 3))
    c_s = np.zeros((n_cache, 3))
    c_e = np.empty((n_slots, 6))
    pq = np.empty((n_slots, 48), qv.dtype)   # (as the lanes: int32 on the 31-bit datapath)
    hit = np.zeros(n_pairs, np.bool_)
    plp = np.empty((n_pairs, LP_ROWS))
    _setup_pairs(cps, pair_patch, pair_ray, origins, dirs, world_frame, bits, guard, accuracy,
                 depth_pad, max_depth, widen, shared, pair_slot, hit, plp, pq, pf, q, p, m, o,
                 d, inv, om, root, frame, c_m, c_f, c_s, c_e)

    next_pair = 0
    active = -1     # _steps first loads a pair into every lane
    while True:
        next_pair, active, n_res = _steps(
            world_frame, guard, max_depth, max_results, max_nodes, stages, depth_pad, store,
            widen, step, pad_step, fast_ok, qv, gv, kb, st_q, st_m, st_b, st_n, lp, bv, tv, code, sel, ls,
            counts, overflow, pf, res_i, res_f, nrm, hit, plp, pq, pair_slot, next_pair,
            active, n_res)
        if active == 0:
            break
        cap *= 2
        res_i = grown(res_i, n_res, cap)
        res_f = grown(res_f, n_res, cap)

    # Drop what abandoned pairs reported before they overflowed
    keep = 0
    for y in range(n_res):
        if not overflow[res_i[y, 0]]:
            if keep != y:
                res_i[keep] = res_i[y]
                res_f[keep] = res_f[y]
            keep += 1
    return res_i[:keep], res_f[:keep], counts, overflow
