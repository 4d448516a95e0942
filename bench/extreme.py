"""The extreme cases of session 20's fuzzing, timed: searches that test a great many boxes,
and raw patch solids with creases.  Not a test; prints a table.

    python bench/extreme.py              # the code as it is
    python bench/extreme.py --one-face   # raw patches all under one face, as before 905f26b

Kernel: a ray parallel to a patch collapsed onto a line, beside it, in the world frame, and
a ray 16 L-bit steps beside a sphere's pole at L = 30, D = 27; each under the default
``KernelConfig.max_nodes`` and, where that finishes in seconds, without a budget (2**40).
Mass properties at tolerance 1e-6: a raw unit cube and a raw tetrahedron (exact volumes),
and models/nurbs_sphere.step's 8448 patches as a raw array (rays).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "tests"))

from solids import cube, tetrahedron  # noqa: E402
from solidray import massprops as _mp  # noqa: E402
from solidray.allhits import all_hits  # noqa: E402
from solidray.kernel import KernelConfig  # noqa: E402


def line_patch():
    """(1, 4, 4, 3): control points i + j along (1, 1, 1): a patch collapsed onto a line."""
    i = np.arange(4.0)
    return ((i[:, None] + i[None, :])[:, :, None] * np.ones(3))[None]


def octant():
    """(4, 4, 3): the bicubic octant of a unit sphere, pole at (0, 0, 1)."""
    k = 0.5523
    prof = [(0.0, 1.0), (k, 1.0), (1.0, k), (1.0, 0.0)]
    lon = [(1.0, 0.0), (1.0, k), (k, 1.0), (0.0, 1.0)]
    return np.array([[[r * lx, r * ly, z] for (lx, ly) in lon] for (r, z) in prof])


def searches():
    print("| search | max_nodes | nodes | reduced | results | s |")
    print("|---|---:|---:|---:|---:|---:|")
    rows = []
    for e, budget in ((10, 2 ** 40), (10, None), (14, None)):
        h_off = 2.0 ** -e
        rows.append((f"line patch, ray 2^-{e} beside it, world frame", line_patch(),
                     [[-1.0, -1.0 + h_off, -1.0 - h_off]], [[1.0, 1.0, 1.0]],
                     dict(frame="world"), budget))
    delta = 16 * 2.0 ** -30
    for mode in ("all", "nearest"):
        for budget in (2 ** 40, None):
            rows.append((f"sphere pole, ray 16 steps beside it, L=30 D=27, {mode}",
                         octant()[None], [[0.6 * delta, 0.8 * delta, 2.0]], [[0.0, 0.0, -1.0]],
                         dict(bits=30, max_depth=27, mode=mode), budget))
    all_hits(rows[0][1], rows[0][2], rows[0][3], KernelConfig(frame="world", max_depth=4))
    for name, P, o, d, kw, budget in rows:
        cfg = KernelConfig(**kw) if budget is None else KernelConfig(max_nodes=budget, **kw)
        t0 = time.perf_counter()
        h = all_hits(P, o, d, cfg, threads=1)
        s = time.perf_counter() - t0
        shown = f"{cfg.max_nodes:.3g}" + (" (default)" if budget is None else "")
        print(f"| {name} | {shown} | {h.nodes[0]:.4g} | {h.reduced[0]} | {len(h)} | {s:.2f} |")


def raw_solids():
    from solidray.cad_import import load_step
    print("\n| raw patch solid, tolerance 1e-6 | patches | volume error | estimate | rays | "
          "converged | s |")
    print("|---|---:|---:|---:|---:|---|---:|")
    sphere = load_step(ROOT / "models" / "nurbs_sphere.step").patches.control_points
    tet = tetrahedron([0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1])
    for name, P, V in (("unit cube", cube(), 1.0), ("tetrahedron", tet, 1.0 / 6.0),
                       ("nurbs_sphere.step's patches", sphere, None)):
        _mp.mass_properties(P, 1e-2)   # (compiled, and the patches' set-up warm)
        t0 = time.perf_counter()
        r = _mp.mass_properties(P, 1e-6).total
        s = time.perf_counter() - t0
        err = "" if V is None else f"{abs(r.volume - V) / V:.2e}"
        print(f"| {name} | {len(P)} | {err} | {r.error_estimate['volume'] / r.volume:.2e} | "
              f"{r.rays} | {r.converged} | {s:.2f} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--one-face", action="store_true",
                    help="raw patches all under one face, as before 905f26b")
    ap.add_argument("--skip-searches", action="store_true")
    args = ap.parse_args(argv)
    if args.one_face:
        _mp._own_faces = lambda ps: ps
    if not args.skip_searches:
        searches()
    raw_solids()


if __name__ == "__main__":
    main()
