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
from solidray.massprops import (InconsistentSolidError, mass_properties,  # noqa: E402
                                occt_reference, relative_errors)


def solids():
    """(name, cadquery shape) of the sweep: booleans, fillets, chamfers, thin walls,
    sweeps, revolutions, a scaled sphere, a part far from the origin and tilted, and
    (last) a self-crossing sweep that mass_properties must refuse."""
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
    # (session 11's hunt: tangent joins, a void, apexes, ruled and smooth lofts, counterbores,
    # a gear, text, a cup, a thin tube, a groove, a hole tangent to a wall, two solids)
    yield "capsule_tangent", wp().cylinder(20, 5).union(wp().sphere(5).translate((0, 0, 10)))
    yield "cross_pipe", (wp().cylinder(40, 5).union(wp("YZ").cylinder(40, 5))
                         .cut(wp().cylinder(40, 4)).cut(wp("YZ").cylinder(40, 4)))
    yield "box_sphere_void", wp().box(30, 30, 30).cut(wp().sphere(8).translate((2, -1, 3)))
    yield "revolve_270", (wp("XZ").spline([(2, 0), (6, 5), (4, 12), (7, 18)], includeCurrent=False)
                          .lineTo(0, 18).lineTo(0, 0).close().revolve(270, (0, 0, 0), (0, 1, 0)))
    yield "full_cone", cq.Solid.makeCone(10, 0, 25)
    yield "loft_ruled", wp().rect(20, 20).workplane(offset=15).circle(8).loft(ruled=True)
    yield "loft_smooth", (wp().rect(20, 12).workplane(offset=10).circle(8)
                          .workplane(offset=10).ellipse(12, 5).workplane(offset=10)
                          .polygon(5, 14).loft(ruled=False))
    yield "cbore_csk_plate", (wp().box(60, 30, 10).faces(">Z").workplane().pushPoints([(-15, 0)])
                              .cboreHole(5, 9, 4).faces(">Z").workplane().pushPoints([(15, 0)])
                              .cskHole(5, 11, 90))
    teeth = []
    for i in range(40):
        a0 = 2 * math.pi * i / 40
        for da, r in ((0, 20), (0.25, 20), (0.35, 22.5), (0.65, 22.5), (0.75, 20)):
            a = a0 + da * 2 * math.pi / 40
            teeth.append((r * math.cos(a), r * math.sin(a)))
    yield "gear40", wp().polyline(teeth).close().extrude(8).faces(">Z").workplane().hole(8)
    yield "text", wp().text("CAD 42", 10, 3)
    yield "cup_shell", wp().cylinder(30, 10).faces(">Z").shell(-1.0)
    yield "thin_tube", wp().circle(10).circle(9.8).extrude(40)
    # (session 22's sweep: a 2 in x 0.065 in stainless tube 25 in long, as in a DEX
    # ST-Developer pipe assembly; its four long silhouettes lie 1.65 mm apart in pairs)
    yield "long_tube", wp("XZ").circle(25.4).circle(23.749).extrude(635)
    yield "oring_groove", cq.Solid.makeCylinder(10, 20, cq.Vector(0, 0, -10)).cut(
        cq.Solid.makeTorus(10, 1.5))
    yield "hole_tangent_wall", wp().box(20, 20, 10).faces(">Z").workplane().center(5, 0).hole(10)
    yield "two_disjoint", wp().box(10, 10, 10).union(wp().sphere(4).translate((30, 0, 0)))
    # Refused, not measured: this sweep's face crosses itself (OCCT's BRepCheck passes it)
    path = wp().spline([(0, 0, 0), (10, 5, 5), (20, -5, 12), (30, 0, 20)], includeCurrent=False)
    yield "sweep_self_crossing", wp("YZ").circle(2).sweep(path, isFrenet=True)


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
        try:
            mp = mass_properties(path, tol)
        except InconsistentSolidError as e:
            print(f"{name:18s} {len(model.patches):6d} refused: {str(e)[:120]}", flush=True)
            continue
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
    if hasattr(shape, "vals") and len(shape.vals()) > 1:
        return cq.Workplane().add(cq.Compound.makeCompound(shape.vals()))
    return cq.Workplane().add(shape.val() if hasattr(shape, "val") else shape)


if __name__ == "__main__":
    main()
