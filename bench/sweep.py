"""Robustness sweep: cadquery solids that are not in models/, each written to STEP and run
through ``mass_properties(path, tolerance)`` against OCCT; prints a table, not a test.

    python bench/sweep.py [--tolerance 1e-4] [--keep DIR] [NAME ...]

Per solid: patches, seconds (after import), rays, inconsistent/repaired rays, and the
relative errors against OCCT (``cad_import.occt_mass_properties``: volume / V, centre /
bbox diagonal, inertia Frobenius / largest principal moment) next to solidray's own
estimates, then OCCT's own spread (its adaptive and plain integrators' difference in the
inertia; nonzero only on freeform faces).  ``ok``: the errors meet the tolerance (10x it
for the inertia, as issue 5's targets); ``bound``: every estimate is at least its error,
or, where not, the error is within OCCT's spread (``ref?``: the reference, not solidray,
is in doubt).
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cadquery as cq  # noqa: E402

from solidray.cad_import import load_step  # noqa: E402
from solidray.massprops import mass_properties, occt_reference, relative_errors  # noqa: E402


def solids():
    """(name, cadquery shape) of the sweep: booleans, fillets, chamfers, thin walls,
    sweeps, revolutions, a scaled sphere, a part far from the origin and tilted."""
    wp = cq.Workplane
    helix = wp().parametricCurve(
        lambda t: (8 * math.cos(6 * math.pi * t), 8 * math.sin(6 * math.pi * t), 20 * t), N=200)
    yield "sphere_cut_box", wp().sphere(10).cut(wp().box(10, 10, 10).translate((5, 5, 5)))
    yield "chamfer_box", wp().box(20, 14, 9).edges().chamfer(2)
    yield "fillet_box_all", wp().box(20, 14, 9).edges().fillet(3)
    yield "tube", wp().circle(10).circle(8).extrude(30)
    yield "revolve_spline", (wp("XZ").spline([(2, 0), (6, 5), (4, 12), (7, 18)],
                                             includeCurrent=False)
                             .lineTo(0, 18).lineTo(0, 0).close().revolve(360, (0, 0, 0), (0, 1, 0)))
    yield "spring", wp("XY").circle(1.0).sweep(helix, isFrenet=True)
    yield "tilted_cylinder", (wp().cylinder(20, 5).rotate((0, 0, 0), (1, 1, 0), 37)
                              .translate((100, -50, 7)))
    yield "hex_nut", (wp().polygon(6, 20).extrude(8).faces(">Z").workplane().hole(10)
                      .edges(">Z or <Z").chamfer(0.8))
    yield "cone_with_bore", wp().add(cq.Solid.makeCone(10, 4, 15)).cut(wp().cylinder(40, 2))
    yield "two_boxes_fused", wp().box(10, 10, 10).union(wp().box(10, 10, 10).translate((10, 0, 0)))
    yield "thin_plate_slots", (wp().box(100, 60, 1.5).faces(">Z").workplane()
                               .rarray(20, 15, 4, 3).slot2D(10, 3).cutThruAll())
    yield "ellipsoid", wp().sphere(5).val().transformGeometry(
        cq.Matrix([[3, 0, 0, 0], [0, 1.5, 0, 0], [0, 0, 1, 0]]))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*")
    ap.add_argument("--tolerance", type=float, default=1e-4)
    ap.add_argument("--keep", type=Path, default=None, help="write the STEP files here")
    args = ap.parse_args(argv)
    tol = args.tolerance
    tmp = tempfile.TemporaryDirectory()
    out = args.keep or Path(tmp.name)
    out.mkdir(parents=True, exist_ok=True)
    mass_properties(ROOT / "models" / "cylinder.step", 1e-1)   # numba cache, thread pool
    print(f"tolerance {tol:g}; errors relative (volume/V, centre/diag, inertia/I_max), "
          f"estimates in brackets")
    head = (f"{'solid':18s} {'P':>6s} {'s':>6s} {'rays':>7s} {'inc/rep':>7s} "
            f"{'vol err':>8s} {'(est)':>8s} {'com err':>8s} {'(est)':>8s} {'I err':>8s} "
            f"{'(est)':>8s} {'OCCT I':>8s} {'ok':>3s} {'bound':>5s}")
    print(head)
    print("-" * len(head))
    for name, shape in solids():
        if args.names and name not in args.names:
            continue
        path = out / f"{name}.step"
        cq.exporters.export(wp_of(shape), str(path))
        model = load_step(path)
        mp = mass_properties(path, tol)
        sec = mp.seconds   # after its own import
        p = mp.total
        ref = occt_reference(model, None)[0][-1]
        e = relative_errors(p, ref, model.length_scale)
        lmax = float(np.max(np.abs(ref["principal_moments"])))
        ee = p.error_estimate
        est = (ee["volume"] / ref["volume"], ee["center_of_mass"] / model.length_scale,
               ee["inertia"] / lmax)
        act = (e["volume"], e["center_of_mass"], e["inertia"])
        sp = ref["spread"]
        spread = (sp["volume"], sp["center_of_mass"], sp["inertia"])
        ok = act[0] <= tol and act[1] <= tol and act[2] <= 10 * tol
        if all(a <= s for a, s in zip(act, est)):
            bound = "yes"
        elif all(a <= s or a <= 2 * d for a, s, d in zip(act, est, spread)):
            bound = "ref?"
        else:
            bound = "NO"
        print(f"{name:18s} {p.patches:6d} {sec:6.2f} {p.rays:7d} "
              f"{p.inconsistent_rays:3d}/{p.repaired_rays:<3d} "
              f"{act[0]:8.1e} {est[0]:8.1e} {act[1]:8.1e} {est[1]:8.1e} {act[2]:8.1e} "
              f"{est[2]:8.1e} {spread[2]:8.1e} {'yes' if ok else 'no':>3s} {bound:>5s}",
              flush=True)


def wp_of(shape):
    return cq.Workplane().add(shape.val() if hasattr(shape, "val") else shape)


if __name__ == "__main__":
    main()
