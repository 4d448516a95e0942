"""Robustness of spans, rays per second against patch count, grouping's cost per ray.

    python bench/grouping.py [--rays 100000] [--speed-only] [--ref REV] [--speed-rays N]

Prints Markdown tables: inconsistent rays among random rays through each watertight test
solid (and a cracked one) and trimmed STEP model, ``all_hits`` / ``spans`` rays per second
on tori of about 10, 1,000 and 100,000 patches (BVH culling: cost follows the patches a
ray meets), and grouping's time per ray (everything :func:`solidray.grouping.spans` does
after ``all_hits`` returns) of the working tree next to ``solidray/grouping.py`` at git
revision REV (default: the last commit before grouping was compiled), with the chip's
results cast once and replayed to both, and whether their outputs are bit for bit equal.
"""
from __future__ import annotations

import argparse
import glob
import hashlib
import importlib.util
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

import solidray.grouping as grouping  # noqa: E402
from solidray.allhits import all_hits, build_bvh  # noqa: E402
from solidray.cad_import import load_step  # noqa: E402
from solidray.grouping import spans  # noqa: E402
from solidray.massprops import ray_frame  # noqa: E402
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


#: grouping.py before its steps were compiled (numpy per step, ~35 us per ray)
REFERENCE_REV = "3aba7d4a3bd92993ad7ea5c45c597ebfc77e9526"
ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def reference_grouping(rev):
    """solidray/grouping.py at git revision ``rev``, imported as solidray._grouping_ref."""
    src = subprocess.run(["git", "-C", ROOT, "show", f"{rev}:solidray/grouping.py"],
                         check=True, capture_output=True, text=True).stdout
    path = os.path.join(tempfile.mkdtemp(), "grouping_ref.py")
    with open(path, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location("solidray._grouping_ref", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


class ReplayHits:
    """all_hits, cast once per distinct set of rays and replayed after (timing grouping)."""

    def __init__(self):
        self.cache = {}

    def __call__(self, cp, o, d, cfg=None, bvh=None, threads=None):
        # (spans passes a PatchSet, older revisions the raw (P, 4, 4, 3) array)
        pts = getattr(cp, "control_points", cp)
        key = hashlib.sha1(np.ascontiguousarray(o).tobytes() + np.ascontiguousarray(d).tobytes()
                           + repr(pts.shape).encode()).hexdigest()
        if key not in self.cache:
            self.cache[key] = all_hits(cp, o, d, cfg, bvh=bvh, threads=threads)
        return self.cache[key]


def bits_equal(a, b):
    """Same dtype, shape and bits (NaN included) of every field of two Spans."""
    def common(x, y):   # the fields both versions have (newer ones add some)
        return [f for f in x.__dataclass_fields__ if f in y.__dataclass_fields__]
    for f in common(a, b):
        x, y = getattr(a, f), getattr(b, f)
        pairs = ([(getattr(x, g), getattr(y, g)) for g in common(x, y)]
                 if f == "crossings" else [(x, y)])
        for p, q in pairs:
            p, q = np.asarray(p), np.asarray(q)
            if p.dtype != q.dtype or p.shape != q.shape:
                return False
            if p.dtype == object:
                if list(p) != list(q):
                    return False
            elif p.tobytes() != q.tobytes():
                return False
    return True


def grouping_speed(args, rng):
    """Table: grouping's us per ray, reference revision vs working tree, medians."""
    ref = reference_grouping(args.ref)
    replay = ReplayHits()
    mods = {"ref": ref, "new": grouping}
    saved = {k: m.all_hits for k, m in mods.items()}
    print(f"\n| model | rays | results / ray | grouping us/ray at {args.ref[:8]} | working tree "
          f"| speed-up | identical |")
    print("|---|---:|---:|---:|---:|---:|---|")
    models = sorted(glob.glob(os.path.join(ROOT, "models", "*.step")))
    tot = {"ref": [], "new": []}
    try:
        for m in mods.values():
            m.all_hits = replay
        for path in models:
            model = load_step(path)
            cp = model.patches.control_points
            bvh = build_bvh(cp)
            n = args.speed_rays
            # mass-properties rays: a grid on the projection plane, along its direction,
            # in blocks as massprops casts them; and random rays from around the part
            fr = ray_frame(cp)
            k = int(np.sqrt(n // 2))
            a, b = np.meshgrid(np.linspace(fr.lo[0], fr.hi[0], k),
                               np.linspace(fr.lo[1], fr.hi[1], k))
            og = fr.origins(a.ravel(), b.ravel())
            dg = np.broadcast_to(fr.axes[2], og.shape)
            lo, hi = cp.min(axis=(0, 1, 2)), cp.max(axis=(0, 1, 2))
            orr, drr = random_rays(rng, n - og.shape[0], 0.5 * (lo + hi),
                                   0.3 * np.linalg.norm(hi - lo))
            casts = [(og[s:s + 8192], dg[s:s + 8192], dict(origins_outside=True))
                     for s in range(0, og.shape[0], 8192)] + [(orr, drr, {})]
            n_rays = sum(c[0].shape[0] for c in casts)
            outs = {key: [spans(model, o, d, bvh=bvh, **kw) if key == "new" else
                          ref.spans(model, o, d, bvh=bvh, **kw) for o, d, kw in casts]
                    for key in mods}
            same = all(bits_equal(x, y) for x, y in zip(outs["ref"], outs["new"]))
            ts = {"ref": [], "new": []}
            for _ in range(args.repeats):
                for key, m in mods.items():   # interleaved: the machine's noise hits both
                    t = time.perf_counter()
                    for o, d, kw in casts:
                        m.spans(model, o, d, bvh=bvh, **kw)
                    ts[key].append((time.perf_counter() - t) / n_rays * 1e6)
            med = {key: float(np.median(v)) for key, v in ts.items()}
            for key in tot:
                tot[key].append(med[key])
            hits = sum(o.hits for o in outs["new"]) / n_rays
            print(f"| {os.path.basename(path)} | {n_rays} | {hits:.1f} | {med['ref']:.2f} | "
                  f"{med['new']:.2f} | {med['ref'] / med['new']:.1f}x | {'yes' if same else 'NO'} |")
    finally:
        for key, m in mods.items():
            m.all_hits = saved[key]
    r, w = float(np.median(tot["ref"])), float(np.median(tot["new"]))
    print(f"| median over models | | | {r:.2f} | {w:.2f} | {r / w:.1f}x | |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--speed-only", action="store_true", help="only grouping's time per ray")
    ap.add_argument("--ref", default=REFERENCE_REV, help="git revision of the reference grouping")
    ap.add_argument("--speed-rays", type=int, default=20_000, help="rays per model for the timing")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"{args.rays} random rays per solid; medians of {args.repeats}")
    if args.speed_only:
        grouping_speed(args, rng)
        return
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

    grouping_speed(args, rng)


if __name__ == "__main__":
    main()
