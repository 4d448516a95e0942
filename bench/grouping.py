"""Robustness of spans and rays per second against patch count.  A script, not a test.

    python bench/grouping.py [--rays 100000]

Prints two Markdown tables: inconsistent rays among random rays through each watertight
test solid (and a cracked one), and ``all_hits`` / ``spans`` rays per second on tori of
about 10, 1,000 and 100,000 patches (BVH culling: cost follows the patches a ray meets).
"""
from __future__ import annotations

import argparse
import glob
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from solidray.allhits import all_hits, build_bvh  # noqa: E402
from solidray.cad_import import load_step  # noqa: E402
from solidray.grouping import spans  # noqa: E402
from reference import random_rotation  # noqa: E402
from solids import bulged_cube, cube, flip, torus  # noqa: E402


def random_rays(rng, n, center, radius):
    a = rng.normal(size=(n, 3))
    a /= np.linalg.norm(a, axis=1)[:, None]
    o = center + 3.0 * radius * a
    return o, center + rng.uniform(-1, 1, (n, 3)) * radius - o


def median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"{args.rays} random rays per solid; medians of {args.repeats}")
    cracked = cube()
    cracked[5, :, :, 0] += 1e-9
    cases = [("cube (6 flat patches)", cube()), ("bulged cube (6 bicubic)", bulged_cube()),
             ("torus (96 patches)", torus()),
             ("hollow cube (nested shells)", np.concatenate([cube(), flip(cube((0.3,) * 3, 0.4))])),
             ("cracked cube (gap 1e-9)", cracked)]
    print("\n| solid | rays | rays hitting | inconsistent (first cast) | repaired | left inconsistent |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, P in cases:
        P = P @ random_rotation(rng).T
        lo, hi = P.min(axis=(0, 1, 2)), P.max(axis=(0, 1, 2))
        o, d = random_rays(rng, args.rays, 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo))
        s = spans(P, o, d)
        print(f"| {name} | {args.rays} | {len(np.unique(s.ray))} | {s.detected} | {s.repaired} | "
              f"{len(np.unique(s.inconsistent))} |")

    models = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "models", "*.step")))
    shared = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "step")
    models += sorted(glob.glob(os.path.join(shared, "*.[sS][tT][eE][pP]")))
    print("\n| STEP model (trimmed) | patches | rays | rays hitting | inconsistent (first cast) | repaired | left | s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for path in models:
        m = load_step(path)
        cp = m.patches.control_points
        lo, hi = cp.min(axis=(0, 1, 2)), cp.max(axis=(0, 1, 2))
        n = max(1000, args.rays // 20)
        o, d = random_rays(rng, n, 0.5 * (lo + hi), 0.3 * np.linalg.norm(hi - lo))
        t = time.perf_counter()
        s = spans(m, o, d)
        dt = time.perf_counter() - t
        print(f"| {os.path.basename(path)} | {len(cp)} | {n} | {len(np.unique(s.ray))} | {s.detected} | "
              f"{s.repaired} | {len(np.unique(s.inconsistent))} | {dt:.2f} |")

    print("\n| patches | rays | pairs tested by the chip / ray | all_hits rays/s | spans rays/s |")
    print("|---:|---:|---:|---:|---:|")
    n_rays = 20_000
    for nu, nv in ((5, 2), (40, 25), (400, 250)):
        P = torus(nu=nu, nv=nv)
        bvh = build_bvh(P)
        lo, hi = P.min(axis=(0, 1, 2)), P.max(axis=(0, 1, 2))
        o, d = random_rays(rng, n_rays, 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo))
        h = all_hits(P, o[:100], d[:100], bvh=bvh)
        th = median_time(lambda: all_hits(P, o, d, bvh=bvh), args.repeats)
        ts = median_time(lambda: spans(P, o, d, bvh=bvh), args.repeats)
        h = all_hits(P, o, d, bvh=bvh)
        print(f"| {len(P)} | {n_rays} | {h.pairs / n_rays:.2f} | {n_rays / th:.3g} | {n_rays / ts:.3g} |")


if __name__ == "__main__":
    main()
