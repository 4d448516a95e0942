"""The ray/patch chip of Pulleyblank and Kapenga, in software.

The chip finds where a ray meets a bicubic Bezier patch by subdividing the patch into
quadrants (additions and halvings only), testing the ray against the axis-aligned box of
each quadrant's control points, and going on depth-first with an explicit stack until a
hit subpatch is smaller than the accuracy requirement or the maximum depth D is reached.
Such a hit subpatch is a *result*.  In all-intersections mode every result is reported;
in nearest mode subpatches entered beyond the current nearest result's box are dropped
and the children are searched near-first.

Datapath and rounding model
---------------------------
The host prescales each ray/patch pair (:func:`_chip.prescale`): the control points are
moved into the chip's frame (world axes, or the ray's own orthonormal frame turned about
the ray to fit the patch, :func:`_chip.align_frame`) about the patch's first control point
(so that rays of one direction share the prescale, :func:`_chip.patch_in_chip`), the
origin goes to the patch's minimum box corner, a power of two ``s`` brings the largest extent into
[1/2, 1), and each coordinate becomes an L-bit unsigned fixed-point number.  The software
datapath keeps ``G = W - L`` guard bits below those L bits (W = 31, or 48 where 31 would
leave too few: :func:`config.datapath_bits`), so values are integers in
units of ``2**-(L+G)`` of the scaled box (a *grid unit*; ``unit`` grid units per world
length).  Five roundings happen, each bounded:

1. Frame change, in float64: the control points and the ray's origin are moved about the
   patch's first control point c0, and their difference is off by at most
   ``gamma_6 (2 ||P - c0||_1 + ||o - c0||_1) + skew (||P - c0||_1 + ||o - c0||_1)`` per
   coordinate (:func:`_chip.ray_in_chip`), ``pre`` grid units (rounded up, plus one).
2. Quantization rounds *down*: ``0 <= exact - q < 2**G``.
3. Subdivision: every halving ``(a + b) >> 1`` truncates.  In one curve split the three
   de Casteljau levels lose at most 1/2, 1 and 3/2 units; errors already present are
   carried by convex combinations and do not grow.  A quadrant split is a split in u then
   in v, so after d levels ``0 <= exact - computed <= E_d = 3 d`` units, always downwards.
4. Stage stores (only with ``stages > 1``): control points stored back to L bits are
   truncated, adding less than ``2**G`` each time.
5. Moving the ray origin to its entry point on the patch's box: at most
   ``2 u (|o| + t |d|)`` per coordinate that moves (in the ray frame the third alone; the
   lateral position is exact).

Because the roundings are one-sided, a subpatch's box is padded by ``pre`` (+ move)
downwards and by ``pre + 2**G + E_d`` (+ stores, + move) upwards; the exact subpatch lies in
the convex hull of its exact control points, hence in that padded box.  Each child box is
clipped to its parent's, which keeps the guarantee and makes boxes nest.  The slab test
widens every slab's t-interval by ``2 gamma_3`` relatively (pbrt-v4), and the world t is
rounded outwards.  Together: **a true intersection of the float64 input patch is never
lost**: the subpatch containing its (u, v) is hit at every level, so some result contains
its (u, v) in its parameter box and its t in [t_in, t_out].  At L = 24 (G = 7) the
padding is ``2**-24 (1 + 2**-7 (3 D + ...))`` of the patch box: about 1.5 quantization
steps at D = 21.  A subpatch whose control points span under one step along every axis is
a result whatever its depth (the chip cannot tell its parts apart).

Eight lanes
-----------
The chip tests one subpatch at a time (:func:`_chip.search`, kept as the reference and used
in nearest mode).  In all mode the host runs eight ray/patch pairs side by side, one per
lane of a vector (:func:`_lanes.search_pairs`; control points in 32-bit lanes, one 256-bit
register per eight values, on the 31-bit datapath, else 64-bit lanes): every step splits the eight current
subpatches and tests their quadrants with vector instructions emitted directly
(:mod:`_simd`, numba intrinsics: numba would not vectorize this itself), and each lane then
goes on depth-first with its own stack.  The integer and floating-point operations are the
chip's, lane for lane and in the same order, so a pair gives the same results, bit for bit,
and the same node and subdivision counts (tested against ``_chip.intersect_pair``).

Entry points
------------
``KernelConfig`` (configuration) and the compiled pieces in ``_chip``, ``_simd`` and
``_lanes``; the host code that casts many rays against many patches is
:func:`solidray.allhits.all_hits`.
"""
from .config import (FRAMES, MODES, NARROW_DATAPATH_BITS, WIDE_DATAPATH_BITS, KernelConfig,
                     datapath_bits)

__all__ = ["KernelConfig", "NARROW_DATAPATH_BITS", "WIDE_DATAPATH_BITS", "datapath_bits", "FRAMES",
           "MODES"]
