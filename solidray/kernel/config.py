"""Configuration of the software chip: word length, depth, accuracy, mode, frame, stages."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

#: Widths of the software datapath in bits: the L bits of a prescaled control point plus
#: the guard bits kept below them (G = width - L), which absorb the subdivision's
#: truncations (3 grid units per level, always downwards).
#:
#: * NARROW (31): every value below 2**31 and every sum in the subdivider below 2**32, so
#:   the eight-lane search holds eight control-point values in one 256-bit register
#:   (``_simd``: 32-bit lanes, the sum wrapping into its exact unsigned value before the
#:   halving).  Used when D levels of truncation stay within half an L-bit step,
#:   ``3 D <= 2**G / 2``: every allowed D (up to 2 L) for L <= 22; L = 23 up to D = 42;
#:   L = 24 (G = 7) up to D = 21, the paper's depth; L = 25 to 28 only up to D = 10, 5, 2, 1.
#: * WIDE (48): every box corner an integer below 2**53 (exact in float64) and every sum
#:   below 2**49; 64-bit lanes.  Used otherwise (always for L >= 29), where 31 bits would
#:   leave boxes padded by many steps.
NARROW_DATAPATH_BITS = 31
WIDE_DATAPATH_BITS = 48


def datapath_bits(bits: int, max_depth: int) -> int:
    """The datapath width for L = ``bits`` and D = ``max_depth`` (see the constants)."""
    g = NARROW_DATAPATH_BITS - bits
    return NARROW_DATAPATH_BITS if g >= 1 and 6 * max_depth <= 2 ** g else WIDE_DATAPATH_BITS

MODES = ("all", "nearest")
FRAMES = ("ray", "world")


@dataclass(frozen=True)
class KernelConfig:
    """Parameters of the ray/patch chip.

    Parameters
    ----------
    bits : int
        L, bits per prescaled control-point component (8 to 30).  24 is the paper's
        Example II, 12 its Example I.
    max_depth : int, optional
        D, the maximum subdivision level (1 to 2 L).  Default ``bits - 3``: 21 for L = 24,
        9 for L = 12, as in the paper's examples.
    accuracy : float, optional
        Accuracy requirement in world units: a hit subpatch whose padded box is smaller
        than this along every axis is a result even above depth D.  Whatever it is, a
        subpatch whose control points span under one L-bit quantization step of its
        patch's box along every axis is a result: the chip cannot tell its parts apart.
    mode : {"all", "nearest"}
        Report every result subpatch, or only the nearest one.
    frame : {"ray", "world"}
        The frame the host prescales each patch into.  "world": axes of the world (the
        chip's boxes are world-axis aligned).  "ray": an orthonormal frame whose third
        axis is the ray, turned about it to fit the patch (its first axis along a projected
        side of the patch's corner parallelogram, whichever gives the smaller rectangle);
        the box test then reduces to a 2D point-in-rectangle test and is exact in
        floating point, and the rectangles fit a slanted patch far more tightly (fewer
        results per crossing: ``bench/grouping.py``'s results per ray).
    max_results : int
        Most results kept for one ray/patch pair (4 to 2**20).  A ray along a curve of the
        surface (lying in a planar face, through a sphere pole) meets about 2**D result
        subpatches; past this many, the host searches the pair again 4 levels shallower,
        which still finds every intersection, at coarser resolution, and counts it.
    max_nodes : int
        Most boxes one ray/patch pair may test (2**10 to 2**40; default 2**26) before the
        host searches it again 4 levels shallower, as for ``max_results`` (counted in
        ``Hits.reduced``).  A ray that passes within the padding of many subpatches without
        meeting them makes the depth-first search test ~4**d boxes: a ray parallel to a
        patch collapsed onto a line, 2**-10 of its size off it, in the world frame, tested
        22 million (2.5 s), each halving of the distance four times as many (hours at
        2**-14); a ray 16 L-bit steps beside a sphere's pole at L = 30, D = 27, 1.8e8
        (15 s).  The legitimate searches of the tests and benchmarks test at most ~2.5e6
        (the pole at L = 24, D = 21), under the default.
    stages : int
        N, the chip's subdivision stages.  With N > 1 the control points of subpatches at
        depths ``k (Ds - 1)``, k = 1 .. N-1, are stored back to L bits (losing the guard
        bits), where ``Ds = ceil((D - 1) / N) + 1``; this is the only way stages change
        numbers.
        1 (default): the stack keeps full-width control points.
    """

    bits: int = 24
    max_depth: int | None = None
    accuracy: float | None = None
    mode: str = "all"
    frame: str = "ray"
    max_results: int = 4096
    stages: int = 1
    max_nodes: int = 2 ** 26
    guard_bits: int = field(init=False)
    datapath: int = field(init=False)
    stage_length: int = field(init=False)

    def __post_init__(self):
        # (numpy integers are integers: taken as Python ints, so the config's bits and
        # its hash do not depend on where a number came from)
        for name in ("bits", "max_depth", "max_results", "stages", "max_nodes"):
            v = getattr(self, name)
            if hasattr(v, "dtype") and getattr(v.dtype, "kind", "") in "iu" and v.ndim == 0:
                object.__setattr__(self, name, int(v))
        if not isinstance(self.bits, (int,)) or isinstance(self.bits, bool) or not 8 <= self.bits <= 30:
            raise ValueError(f"bits must be an integer from 8 to 30, got {self.bits!r}")
        depth = self.bits - 3 if self.max_depth is None else self.max_depth
        if not isinstance(depth, int) or isinstance(depth, bool) or not 1 <= depth <= 2 * self.bits:
            raise ValueError(f"max_depth must be an integer from 1 to 2*bits={2 * self.bits}, got {depth!r}")
        object.__setattr__(self, "max_depth", depth)
        if self.accuracy is not None:
            acc = float(self.accuracy)
            if not (math.isfinite(acc) and acc > 0.0):
                raise ValueError(f"accuracy must be a positive finite length, got {self.accuracy!r}")
            object.__setattr__(self, "accuracy", acc)
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {self.frame!r}")
        # (at least 4: a depth-1 search can return 4, and the host's shallower searches
        # stop there; with fewer a pair with more results was searched again forever)
        if not isinstance(self.max_results, int) or isinstance(self.max_results, bool) or not 4 <= self.max_results <= 2 ** 20:
            raise ValueError(f"max_results must be an integer from 4 to 2**20, got {self.max_results!r}")
        if not isinstance(self.max_nodes, int) or isinstance(self.max_nodes, bool) or not 2 ** 10 <= self.max_nodes <= 2 ** 40:
            raise ValueError(f"max_nodes must be an integer from 2**10 to 2**40, got {self.max_nodes!r}")
        if not isinstance(self.stages, int) or isinstance(self.stages, bool) or not 1 <= self.stages <= depth:
            raise ValueError(f"stages must be an integer from 1 to max_depth={depth}, got {self.stages!r}")
        object.__setattr__(self, "datapath", datapath_bits(self.bits, depth))
        object.__setattr__(self, "guard_bits", self.datapath - self.bits)
        object.__setattr__(self, "stage_length", -(-(depth - 1) // self.stages) + 1)

    @property
    def nearest(self) -> bool:
        return self.mode == "nearest"
