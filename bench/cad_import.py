"""Benchmark of STEP import: per model, import seconds, faces, patches, largest measured fit
error, and patches per face type.  Prints a table; not a test.

    python bench/cad_import.py [--rel 1e-7] [FILE.step ...]

Without files it runs every ``models/*.step`` and, where present, ``../shared/step/*``.
All lengths are millimetres (each model's file unit is shown).
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from solidray import tolerances  # noqa: E402
from solidray.cad_import import load_step  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", type=Path)
    ap.add_argument("--rel", type=float, default=tolerances.FIT_TOLERANCE_REL,
                    help="fit tolerance relative to the bbox diagonal")
    args = ap.parse_args(argv)
    files = args.files or sorted((ROOT / "models").glob("*.step")) + sorted(
        p for p in (ROOT.parent / "shared" / "step").glob("*") if p.suffix.lower() == ".step")
    load_step(files[0], relative_tolerance=args.rel)  # warm-up: numba cache, OCCT init
    print(f"fit tolerance = {args.rel:g} x bbox diagonal; lengths in mm")
    head = (f"{'model':42s} {'unit':>10s} {'solids':>6s} {'faces':>5s} {'patches':>7s} "
            f"{'tol mm':>9s} {'max err mm':>10s} {'err/tol':>7s} {'s':>6s}  patches per type")
    print(head)
    print("-" * len(head))
    total = 0.0
    for f in files:
        t = time.perf_counter()
        m = load_step(f, relative_tolerance=args.rel)
        dt = time.perf_counter() - t
        total += dt
        per = Counter()
        for face in m.faces:
            per[face.surface_type] += face.patch_slice.stop - face.patch_slice.start
        types = " ".join(f"{k}:{v}" for k, v in sorted(per.items()))
        print(f"{f.name[:42]:42s} {m.file_unit:>10s} {len(m.solids):6d} {len(m.faces):5d} "
              f"{len(m.patches):7d} {m.tolerance:9.2e} {m.fit_error:10.2e} "
              f"{m.fit_error / m.tolerance:7.3f} {dt:6.2f}  {types}")
        for w in m.warnings:
            print(f"{'':42s} warning: {w}")
    print(f"total import time {total:.2f} s")


if __name__ == "__main__":
    main()
