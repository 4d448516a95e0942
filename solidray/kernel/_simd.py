"""Eight-lane SIMD pieces of the chip's datapath, as numba intrinsics.

numba does not vectorize the subdivider by itself: its arrays carry no aliasing
information, so LLVM cannot reorder one lane's loads above another lane's stores, and
numba ships with the SLP vectorizer off.  These two intrinsics therefore emit LLVM vector
IR directly: every control-point value is an ``<8 x i32>`` (one AVX2 register) on the
31-bit datapath, an ``<8 x i64>`` on the 48-bit one (:mod:`solidray.kernel.config`), one
lane per subpatch, and the arithmetic is the scalar datapath's
(:func:`solidray.kernel._chip.split_grid`, on int64), lane by lane, bit for bit: adds,
shifts right by one (truncation), and min/max.  The datapath is never negative, and on the
31-bit one a value fits 31 bits and the sum of two fits 32: the 32-bit add wraps into the
right unsigned sum, which the logical shift halves exactly.

Layouts (C-contiguous, lanes last, ``LANES`` = 8 columns; q, g, kb int32 or int64 alike)
------------------------------------------------------------------------------------
* ``q (48, 8)``: control points, row ``16 c + 4 i + j`` (coordinate c, u-index i, v-index j);
* ``g (147, 8)``: the 7 x 7 grid of a split, row ``49 c + 7 i + j``; quadrant (a, b) is
  rows ``i`` in ``3a .. 3a+3``, ``j`` in ``3b .. 3b+3``;
* ``kb (24, 8)``: the integer extent of each quadrant, row ``6 k + 2 c`` (min) and
  ``6 k + 2 c + 1`` (max), ``k = 2 a + b``;
* ``sel (8,)``: a quadrant index per lane, or -1;
* ``lp (16, 8)`` float: per-lane test parameters, rows :data:`LP_OM` (3: ray origin),
  :data:`LP_INV` (3: 1 / direction, 0 where the direction component is 0), :data:`LP_PADLO`,
  :data:`LP_PADHI` (the rounding model's padding at the children's depth), :data:`LP_ACC`
  (the accuracy, grid units), :data:`LP_BOX` (6: the parent box, lo then hi) and
  :data:`LP_LEAF` (1 where the children are at the maximum depth, else 0);
* ``boxes (24, 8)`` float: each quadrant's padded, clipped box, row ``6 k + 2 c`` (lo) and
  ``6 k + 2 c + 1`` (hi); ``tt (8, 8)`` float: row ``2 k`` t_in, ``2 k + 1`` t_out;
* ``code (7, 8)`` int: rows 0-3 per quadrant 0 (missed), 1 (hit: descend) or 2 (hit and
  a result: below the accuracy, or at the maximum depth); then :data:`CODE_FIRST`,
  :data:`CODE_DESCEND` and :data:`CODE_RESULTS`;
* ``ls (5, 8)`` int: per-lane state, rows :data:`LS_DEPTH` ... :data:`LS_PAIR`.
"""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core.errors import TypingError
from numba.extending import intrinsic

#: Subpatches processed side by side: one 256-bit vector of int32.
LANES = 8
#: The integer types of the control-point rows.
DATAPATH_TYPES = (types.int32, types.int64)

LP_OM, LP_INV, LP_PADLO, LP_PADHI, LP_ACC, LP_BOX, LP_LEAF = 0, 3, 6, 7, 8, 9, 15
LP_ROWS = 16
#: Rows of ``code`` after the four per-quadrant codes: the first quadrant to descend into
#: (-1 if none), how many to descend into, how many results.
CODE_FIRST, CODE_DESCEND, CODE_RESULTS = 4, 5, 6
CODE_ROWS = 7
#: Rows of the int64 lane state ``ls (5, 8)``: depth, (iu, iv) of the current subpatch,
#: subdivisions since the lane took its pair, and the pair (-1: the lane is idle).
LS_DEPTH, LS_IU, LS_IV, LS_SUBS, LS_PAIR = 0, 1, 2, 3, 4
LS_ROWS = 5

_I64 = ir.IntType(64)
_VEC = ir.VectorType(_I64, LANES)
_I32 = ir.IntType(32)
_VEC32 = ir.VectorType(_I32, LANES)
_F64 = ir.DoubleType()
_FVEC = ir.VectorType(_F64, LANES)


def _check(name, arr, dtype=types.int64):
    if not (isinstance(arr, types.Array) and arr.dtype == dtype and arr.layout == "C"):
        raise TypingError(f"{name} must be a C-contiguous {dtype} array, got {arr}")


def _check_rows(*arrs):
    """q, g, kb: C-contiguous 2-D arrays of one of DATAPATH_TYPES, all the same."""
    dt = arrs[0].dtype if isinstance(arrs[0], types.Array) else None
    for arr in arrs:
        if not (isinstance(arr, types.Array) and arr.dtype in DATAPATH_TYPES
                and arr.dtype == dt and arr.layout == "C"):
            raise TypingError(f"control-point rows must be C-contiguous int32 or int64 "
                              f"arrays of one type, got {arr}")


class _Rows:
    """Vector loads and stores of whole rows of a (rows, LANES) int32, int64 or float64
    array."""

    def __init__(self, context, builder, aryty, value):
        self.builder = builder
        self.data = context.make_array(aryty)(context, builder, value).data
        self.vec = {types.float64: _FVEC, types.int32: _VEC32}.get(aryty.dtype, _VEC)

    def _ptr(self, row):
        p = self.builder.gep(self.data, [ir.Constant(_I64, row * LANES)])
        return self.builder.bitcast(p, self.vec.as_pointer())

    def load(self, row):
        return self.builder.load(self._ptr(row), align=8)

    def store(self, row, v):
        self.builder.store(v, self._ptr(row), align=8)


def _casteljau(b, a0, a1, a2, a3):
    """One curve split at 1/2 by adding and halving: 4 points -> 7 (as split_grid).

    The halving is a *logical* shift right of the sum: the datapath's values are never
    negative (``prescale`` quantizes ``p - m >= 0`` and every later value is an average of
    them), and in 32-bit lanes below 2**31, so the sum is below 2**32 and this equals
    split_grid's int64 ``(a + b) >> 1`` bit for bit.  (AVX2 has no 64-bit arithmetic
    shift; the logical one is one instruction.)
    """
    one = ir.Constant(a0.type, [1] * LANES)

    def avg(x, y):
        return b.lshr(b.add(x, y), one)

    ab = avg(a0, a1)
    bc = avg(a1, a2)
    cd = avg(a2, a3)
    abc = avg(ab, bc)
    bcd = avg(bc, cd)
    return [a0, ab, abc, avg(abc, bcd), bcd, cd, a3]


@intrinsic
def split_extents(typingctx, q, g, kb):
    """Split eight subpatches into quadrants and take each quadrant's integer extent.

    ``split_extents(q, g, kb)``: reads ``q (48, 8)``, writes ``g (147, 8)`` and
    ``kb (24, 8)``, all int32 or all int64 (see the module docstring).  Lane for lane, ``g``
    is exactly :func:`solidray.kernel._chip.split_grid` (split in u, then in v) and ``kb``
    the min and max of each quadrant's 16 control points per coordinate.
    """
    _check_rows(q, g, kb)
    sig = types.void(q, g, kb)

    def codegen(context, builder, signature, args):
        qa = _Rows(context, builder, signature.args[0], args[0])
        ga = _Rows(context, builder, signature.args[1], args[1])
        ka = _Rows(context, builder, signature.args[2], args[2])

        def vmin(x, y):
            return builder.select(builder.icmp_signed("<", x, y), x, y)

        def vmax(x, y):
            return builder.select(builder.icmp_signed(">", x, y), x, y)

        for c in range(3):
            rows = [qa.load(16 * c + k) for k in range(16)]
            # Split along u: column j of 4 points becomes 7
            h = [[None] * 4 for _ in range(7)]
            for j in range(4):
                col = _casteljau(builder, rows[j], rows[4 + j], rows[8 + j], rows[12 + j])
                for i in range(7):
                    h[i][j] = col[i]
            # Split along v: each of the 7 rows of 4 points becomes 7
            grid = [_casteljau(builder, *h[i]) for i in range(7)]
            for i in range(7):
                for j in range(7):
                    ga.store(49 * c + 7 * i + j, grid[i][j])
            # Extent of each quadrant, from the row halves it shares with its neighbours
            half_lo = [[None] * 2 for _ in range(7)]
            half_hi = [[None] * 2 for _ in range(7)]
            for i in range(7):
                for bb in range(2):
                    lo = hi = grid[i][3 * bb]
                    for j in range(3 * bb + 1, 3 * bb + 4):
                        lo = vmin(lo, grid[i][j])
                        hi = vmax(hi, grid[i][j])
                    half_lo[i][bb] = lo
                    half_hi[i][bb] = hi
            for k in range(4):
                a, bb = divmod(k, 2)
                lo = half_lo[3 * a][bb]
                hi = half_hi[3 * a][bb]
                for i in range(3 * a + 1, 3 * a + 4):
                    lo = vmin(lo, half_lo[i][bb])
                    hi = vmax(hi, half_hi[i][bb])
                ka.store(6 * k + 2 * c, lo)
                ka.store(6 * k + 2 * c + 1, hi)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def take_quadrants(typingctx, g, sel, q, boxes, lp):
    """Load each lane's chosen quadrant of a split grid as its next subpatch.

    ``take_quadrants(g, sel, q, boxes, lp)``: for every lane, the 48 control points of
    quadrant ``sel[lane]`` of ``g (147, 8)`` replace that lane's column of ``q (48, 8)``,
    and its box in ``boxes (24, 8)`` the lane's parent box in ``lp``.  A lane whose
    ``sel`` is not 0, 1 or 2 gets quadrant 3: the caller overwrites lanes it did not mean
    to move.  Selects only: the values are copied exactly.
    """
    _check_rows(g, q)
    for name, arr in (("boxes", boxes), ("lp", lp)):
        _check(name, arr, types.float64)
    if not (isinstance(sel, types.Array) and sel.dtype == types.int64 and sel.layout == "C"
            and sel.ndim == 1):
        raise TypingError(f"sel must be a C-contiguous 1-D int64 array, got {sel}")
    sig = types.void(g, sel, q, boxes, lp)

    def codegen(context, builder, signature, args):
        ga = _Rows(context, builder, signature.args[0], args[0])
        sa = _Rows(context, builder, signature.args[1], args[1])
        qa = _Rows(context, builder, signature.args[2], args[2])
        ba = _Rows(context, builder, signature.args[3], args[3])
        pa = _Rows(context, builder, signature.args[4], args[4])
        s = sa.load(0)
        pick = [builder.icmp_signed("==", s, ir.Constant(_VEC, [k] * LANES)) for k in range(3)]
        for c in range(3):
            for i in range(4):
                for j in range(4):
                    v = ga.load(49 * c + 7 * (3 + i) + 3 + j)
                    for k in reversed(range(3)):
                        a, bb = divmod(k, 2)
                        v = builder.select(pick[k], ga.load(49 * c + 7 * (3 * a + i) + 3 * bb + j), v)
                    qa.store(16 * c + 4 * i + j, v)
        for c in range(3):
            for side in range(2):
                v = ba.load(6 * 3 + 2 * c + side)
                for k in reversed(range(3)):
                    v = builder.select(pick[k], ba.load(6 * k + 2 * c + side), v)
                pa.store(LP_BOX + 3 * side + c, v)
        return context.get_dummy_value()

    return sig, codegen


def _quadrant_tests(kb, lp, widen, step, boxes, tt, code, ray_frame):
    """The typing and codegen of :func:`quadrant_tests` (``ray_frame`` False) and
    :func:`quadrant_tests_ray` (True)."""
    _check_rows(kb)
    for name, arr in (("lp", lp), ("boxes", boxes), ("tt", tt)):
        _check(name, arr, types.float64)
    _check("code", code)
    if widen != types.float64 or step != types.float64:
        raise TypingError(f"widen and step must be float64, got {widen}, {step}")
    sig = types.void(kb, lp, widen, step, boxes, tt, code)

    def codegen(context, builder, signature, args):
        ka = _Rows(context, builder, signature.args[0], args[0])
        pa = _Rows(context, builder, signature.args[1], args[1])
        ba = _Rows(context, builder, signature.args[4], args[4])
        ta = _Rows(context, builder, signature.args[5], args[5])
        ca = _Rows(context, builder, signature.args[6], args[6])
        splat = ir.Constant(_FVEC, ir.Undefined)
        step_v = ir.Constant(_FVEC, ir.Undefined)
        for lane in range(LANES):
            splat = builder.insert_element(splat, args[2], ir.Constant(ir.IntType(32), lane))
            step_v = builder.insert_element(step_v, args[3], ir.Constant(ir.IntType(32), lane))
        fabs = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_FVEC, [_FVEC]),
                                              f"llvm.fabs.v{LANES}f64")

        def fmax(a, b):  # numba's max(a, b)
            return builder.select(builder.fcmp_ordered(">", b, a), b, a)

        def fmin(a, b):  # numba's min(a, b)
            return builder.select(builder.fcmp_ordered("<", b, a), b, a)

        def fconst(x):
            return ir.Constant(_FVEC, [x] * LANES)

        # Extents to double, exactly: int32 natively; int64 (below 2**52, never negative:
        # AVX2 has no int64 -> double) by OR-ing in the exponent of 2**52 and
        # subtracting 2**52
        wide = signature.args[0].dtype == types.int64
        magic_i = ir.Constant(_VEC, [0x4330000000000000] * LANES)
        magic_f = fconst(2.0 ** 52)

        def to_float(v):
            if wide:
                return builder.fsub(builder.bitcast(builder.or_(v, magic_i), _FVEC), magic_f)
            return builder.sitofp(v, _FVEC)

        o = [pa.load(LP_OM + c) for c in range(3)]
        inv = [pa.load(LP_INV + c) for c in range(3)]
        # In the ray frame the direction is (0, 0, 1) exactly (_chip.ray_in_chip), so
        # inv = (0, 0, 1): axes 0 and 1 are flat and axis 2 is not, known here
        flat = ([True, True, False] if ray_frame else
                [builder.fcmp_ordered("==", inv[c], fconst(0.0)) for c in range(3)])
        pad_lo = pa.load(LP_PADLO)
        pad_hi = pa.load(LP_PADHI)
        # A result below the accuracy, or whose control points span under one L-bit step
        # (its padded box under the step plus the padding): as _chip.search, exact integers
        acc = fmax(pa.load(LP_ACC), builder.fadd(builder.fadd(step_v, pad_lo), pad_hi))
        leaf = builder.fcmp_ordered("!=", pa.load(LP_LEAF), fconst(0.0))
        plo = [pa.load(LP_BOX + c) for c in range(3)]
        phi = [pa.load(LP_BOX + 3 + c) for c in range(3)]
        true = ir.Constant(ir.VectorType(ir.IntType(1), LANES), [1] * LANES)

        def iconst(x):
            return ir.Constant(_VEC, [x] * LANES)

        def outside(c, flo, fhi):
            # the origin off the box's interval on axis c
            return builder.or_(builder.fcmp_ordered("<", o[c], flo),
                               builder.fcmp_ordered(">", o[c], fhi))

        def slab(c, flo, fhi):
            # the ray's t-interval in the box's slab on axis c, widened by 2 gamma_3 (see
            # _chip.slab)
            sa = builder.fmul(builder.fsub(flo, o[c]), inv[c])
            sb = builder.fmul(builder.fsub(fhi, o[c]), inv[c])
            lo_t = fmin(sa, sb)
            hi_t = fmax(sa, sb)
            lo_t = builder.fsub(lo_t, builder.fmul(builder.call(fabs, [lo_t]), splat))
            hi_t = builder.fadd(hi_t, builder.fmul(builder.call(fabs, [hi_t]), splat))
            return lo_t, hi_t

        first = iconst(-1)
        n_desc = iconst(0)
        n_res = iconst(0)
        for k in reversed(range(4)):
            t0 = fconst(0.0)
            t1 = fconst(float("inf"))
            inside = true
            small = true
            for c in range(3):
                lo = to_float(ka.load(6 * k + 2 * c))
                hi = to_float(ka.load(6 * k + 2 * c + 1))
                flo = fmax(builder.fsub(lo, pad_lo), plo[c])
                fhi = fmin(builder.fadd(hi, pad_hi), phi[c])
                ba.store(6 * k + 2 * c, flo)
                ba.store(6 * k + 2 * c + 1, fhi)
                if ray_frame:
                    # The same operations, less those whose result the known flags
                    # discard: a flat axis only checks the origin, the other only the slab
                    if flat[c]:
                        inside = builder.and_(inside, builder.not_(outside(c, flo, fhi)))
                    else:
                        lo_t, hi_t = slab(c, flo, fhi)
                        t0 = fmax(t0, lo_t)
                        t1 = fmin(t1, hi_t)
                else:
                    # An axis across the ray: an exact interval check on the origin
                    inside = builder.and_(inside, builder.or_(builder.not_(flat[c]),
                                                              builder.not_(outside(c, flo, fhi))))
                    # Any other axis: the slab
                    lo_t, hi_t = slab(c, flo, fhi)
                    t0 = builder.select(flat[c], t0, fmax(t0, lo_t))
                    t1 = builder.select(flat[c], t1, fmin(t1, hi_t))
                below = builder.fcmp_ordered("<", builder.fsub(fhi, flo), acc)
                small = builder.and_(small, below)
            ta.store(2 * k, t0)
            ta.store(2 * k + 1, t1)
            hit = builder.and_(inside, builder.not_(builder.fcmp_ordered(">", t0, t1)))
            result = builder.or_(small, leaf)
            ca.store(k, builder.select(hit, builder.select(result, iconst(2), iconst(1)), iconst(0)))
            descend = builder.and_(hit, builder.not_(result))
            first = builder.select(descend, iconst(k), first)
            n_desc = builder.add(n_desc, builder.zext(descend, _VEC))
            n_res = builder.add(n_res, builder.zext(builder.and_(hit, result), _VEC))
        ca.store(CODE_FIRST, first)
        ca.store(CODE_DESCEND, n_desc)
        ca.store(CODE_RESULTS, n_res)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def quadrant_tests(typingctx, kb, lp, widen, step, boxes, tt, code):
    """Slab tests of eight rays against the padded boxes of their four quadrants each.

    ``quadrant_tests(kb, lp, widen, step, boxes, tt, code)`` is :func:`_chip.quadrant_tests`
    and the termination test of :func:`_chip.search` (``step``: one L-bit step, ``2**G``
    grid units), lane for lane, with the same floating-point
    operations in the same order (numba's ``max(a, b)`` is ``b if b > a else a``), so that a
    hit's box and t-interval are the same bits.  It evaluates every axis of every quadrant
    (the scalar code stops at a quadrant's first missed axis); missed quadrants' boxes and
    t are left unspecified.
    """
    return _quadrant_tests(kb, lp, widen, step, boxes, tt, code, False)


@intrinsic
def quadrant_tests_ray(typingctx, kb, lp, widen, step, boxes, tt, code):
    """:func:`quadrant_tests` for lanes whose rays are in the ray frame: every active lane's
    ``inv`` is (0, 0, 1) (the ray along the third axis, :func:`_chip.ray_in_chip`), so axes
    0 and 1 only check the origin and axis 2 only runs the slab.  The same bits as
    :func:`quadrant_tests` on such lanes, with about a third fewer instructions; an idle
    lane's output is unspecified."""
    return _quadrant_tests(kb, lp, widen, step, boxes, tt, code, True)


@intrinsic
def advance(typingctx, code, ls, lp, sel, leaf_depth, pad_step, fast_ok):
    """Move every lane on the common path one level down, at once.

    ``advance(code, ls, lp, sel, leaf_depth, pad_step, fast_ok)``, after
    :func:`quadrant_tests`: every active lane counts a subdivision (``ls[LS_SUBS]``).  A
    lane with exactly one quadrant to descend into and no result (and ``fast_ok``) goes on
    with it: ``sel`` gets the quadrant, its depth and (iu, iv) are updated, its padding
    grows by ``pad_step`` (the rounding model's growth per level, exact in float64) and
    its leaf flag is set when the new depth reaches ``leaf_depth``.  Every other active
    lane gets ``sel = -1``, for the scalar host code.

    Returns those other active lanes as a bit mask (bit ``lane``), so that the host visits
    just them.
    """
    _check("code", code)
    _check("ls", ls)
    _check("lp", lp, types.float64)
    _check("sel", sel)
    if leaf_depth != types.int64 or pad_step != types.float64 or fast_ok != types.boolean:
        raise TypingError("advance: leaf_depth int64, pad_step float64, fast_ok bool")
    sig = types.int64(code, ls, lp, sel, leaf_depth, pad_step, fast_ok)

    def codegen(context, builder, signature, args):
        ca = _Rows(context, builder, signature.args[0], args[0])
        la = _Rows(context, builder, signature.args[1], args[1])
        pa = _Rows(context, builder, signature.args[2], args[2])
        sa = _Rows(context, builder, signature.args[3], args[3])

        def splat(value, vec):
            v = ir.Constant(vec, ir.Undefined)
            for lane in range(LANES):
                v = builder.insert_element(v, value, ir.Constant(ir.IntType(32), lane))
            return v

        def iconst(x):
            return ir.Constant(_VEC, [x] * LANES)

        leaf_at = splat(args[4], _VEC)
        step = splat(args[5], _FVEC)
        ok = builder.icmp_unsigned("!=", args[6], ir.Constant(args[6].type, 0))
        active = builder.icmp_signed(">=", la.load(LS_PAIR), iconst(0))
        fast = builder.and_(active, builder.icmp_signed("==", ca.load(CODE_DESCEND), iconst(1)))
        fast = builder.and_(fast, builder.icmp_signed("==", ca.load(CODE_RESULTS), iconst(0)))
        fast = builder.and_(fast, splat(ok, ir.VectorType(ir.IntType(1), LANES)))
        slow = builder.and_(active, builder.not_(fast))
        la.store(LS_SUBS, builder.add(la.load(LS_SUBS), builder.zext(active, _VEC)))
        first = ca.load(CODE_FIRST)
        sa.store(0, builder.select(fast, first, iconst(-1)))
        depth = builder.select(fast, builder.add(la.load(LS_DEPTH), iconst(1)), la.load(LS_DEPTH))
        la.store(LS_DEPTH, depth)
        for row, bit in ((LS_IU, builder.ashr(first, iconst(1))),
                         (LS_IV, builder.and_(first, iconst(1)))):
            old = la.load(row)
            la.store(row, builder.select(fast, builder.add(builder.shl(old, iconst(1)), bit), old))
        pad = pa.load(LP_PADHI)
        pa.store(LP_PADHI, builder.select(fast, builder.fadd(pad, step), pad))
        leaf = builder.uitofp(builder.icmp_signed(">=", depth, leaf_at), _FVEC)
        pa.store(LP_LEAF, builder.select(fast, leaf, pa.load(LP_LEAF)))
        bits = builder.bitcast(slow, ir.IntType(LANES))
        return builder.zext(bits, _I64)

    return sig, codegen


@intrinsic
def lowest_lane(typingctx, mask):
    """Index of the lowest set bit of a non-zero int64 lane mask (``llvm.cttz``)."""
    if mask != types.int64:
        raise TypingError(f"mask must be int64, got {mask}")
    sig = types.int64(mask)

    def codegen(context, builder, signature, args):
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(_I64, [_I64, ir.IntType(1)]), "llvm.cttz.i64")
        return builder.call(fn, [args[0], ir.Constant(ir.IntType(1), 1)])

    return sig, codegen
