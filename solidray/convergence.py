"""``solidray convergence``: error against run time, for solidray and for the usual peer.

For one STEP file, against OCCT's ``BRepGProp`` values (:func:`solidray.cad_import.
occt_mass_properties`) it times, end to end (after import):

* solidray's :func:`solidray.massprops.mass_properties` over a sequence of tolerances
  (default chip), and at one tolerance over the chip's bits L and depth D;
* the peer: OCCT's mesher (as cadquery's ``tessellate`` runs it) at decreasing linear
  deflections, then ``trimesh``'s ``mass_properties`` of the triangles.

Errors are relative: volume / V, centre of mass / bbox diagonal, inertia (Frobenius of the
difference) / largest principal moment.  Writes ``convergence.csv``, ``convergence.md`` and
``convergence.png`` (three log-log panels against seconds) into ``--out``.
"""
from __future__ import annotations

import csv
import math
import os
import time

import numpy as np

from . import tolerances
from .massprops import _positive_float, mass_properties, occt_reference, relative_errors

__all__ = ["convergence_rows", "write_outputs", "add_arguments", "run"]

FIELDS = ("method", "setting", "seconds", "volume", "center_of_mass", "inertia",
          "estimate_volume", "rays")


def _peer(model, index, deflection, ref, diag, angular=0.1):
    import trimesh

    from .cad_import import occt_tessellation
    t0 = time.perf_counter()
    v, f = occt_tessellation(model, index, deflection, angular)
    mesh = trimesh.Trimesh(v, f, process=True)
    mp = mesh.mass_properties
    sec = time.perf_counter() - t0
    V = float(mp["volume"])
    com = np.asarray(mp["center_mass"], float)
    inertia = np.asarray(mp["inertia"], float)
    lmax = float(np.max(np.abs(ref["principal_moments"])))
    return {"method": "trimesh on OCCT mesh", "setting": f"deflection {deflection:.3g} mm",
            "seconds": sec, "volume": abs(V - ref["volume"]) / abs(ref["volume"]),
            "center_of_mass": float(np.linalg.norm(com - ref["center_of_mass"])) / diag,
            "inertia": float(np.linalg.norm(inertia - ref["inertia"])) / lmax,
            "estimate_volume": float("nan"), "rays": 0}


def _fitted(model, tol, cache):
    """``model`` imported again at the fit tolerance that ``tol`` asks for
    (:func:`solidray.tolerances.fit_tolerance_rel`), as ``solidray massprops`` imports it;
    the model itself if it has no file or already has that fit."""
    from . import tolerances
    from .cad_import import load_step
    rel = tolerances.fit_tolerance_rel(tol)
    path = getattr(model, "path", None)
    if path is None or (getattr(model, "relative_tolerance", None) is not None
                        and math.isclose(model.relative_tolerance, rel, rel_tol=1e-9)):
        return model
    if rel not in cache:
        full = load_step(path, relative_tolerance=rel)
        if len(full.solids) != len(model.solids):
            # a model cut to one solid (Model.solid_model): the same solid of the new import
            same = [i for i, s in enumerate(full.solids) if s.path == model.solids[0].path]
            full = full.solid_model(same[0]) if len(model.solids) == 1 and same else model
        cache[rel] = full
    return cache[rel]


def convergence_rows(model, tolerances=(1e-1, 1e-2, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6),
                     chips=((12, 9), (16, 13), (24, 12), (24, 16), (24, 21)), chip_tolerance=1e-2,
                     deflections_rel=(1e-2, 1e-3, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7),
                     max_seconds=60.0,
                     solid=0, progress=None, reference=None):
    """Rows of (method, setting, seconds, relative errors) for one solid of a model.

    Each sequence stops after the first run that takes longer than ``max_seconds``.  A
    warm-up run at the coarsest tolerance comes first, untimed, so that numba's compilation
    is not counted.  Each solidray tolerance runs on the model imported at the fit
    tolerance it asks for, as ``solidray massprops`` does (the import is not timed).
    ``reference``: OCCT's values for the solid (:func:`solidray.massprops.occt_reference`),
    computed here when not given.
    """
    from .kernel import KernelConfig
    ref = occt_reference(model, None, 1.0, [solid])[0][0] if reference is None else reference
    diag = model.length_scale
    rows = []

    def say(text):
        if progress is not None:
            progress(text)

    # Compile (or load from numba's cache) every kernel once, untimed: the table is about
    # the method's run time, not about the first call's compilation
    say("warm-up")
    mass_properties(model, max(tolerances), solid=solid)
    fitted = {}
    for tol in tolerances:
        say(f"solidray tolerance {tol:g}")
        # (as solidray massprops: a solid whose fit term would take most of the
        # tolerance is fitted again, and the time says so)
        mp = mass_properties(_fitted(model, tol, fitted), tol, solid=solid, refit=True)
        e = relative_errors(mp.total, ref, diag)
        rows.append({"method": "solidray", "setting": f"tolerance {tol:g}", "seconds": mp.seconds,
                     **{k: e[k] for k in ("volume", "center_of_mass", "inertia")},
                     "estimate_volume": mp.total.error_estimate["volume"] / mp.total.volume,
                     "rays": mp.total.rays})
        if mp.seconds > max_seconds:
            break
    for bits, depth in chips:
        say(f"solidray L={bits} D={depth}")
        cfg = KernelConfig(bits=bits, max_depth=depth)
        mp = mass_properties(model, chip_tolerance, solid=solid, config=cfg)
        e = relative_errors(mp.total, ref, diag)
        rows.append({"method": "solidray chip", "setting": f"L={bits} D={depth} tol {chip_tolerance:g}",
                     "seconds": mp.seconds,
                     **{k: e[k] for k in ("volume", "center_of_mass", "inertia")},
                     "estimate_volume": mp.total.error_estimate["volume"] / mp.total.volume,
                     "rays": mp.total.rays})
    for rel in deflections_rel:
        say(f"trimesh deflection {rel:g} x diag")
        row = _peer(model, solid, rel * diag, ref, diag)
        rows.append(row)
        if row["seconds"] > max_seconds:
            break
    return rows


def write_outputs(rows, out_dir, title="", spread=None) -> list:
    """Write convergence.csv, convergence.md and convergence.png; return their paths.

    ``spread`` (the reference's ``spread``, :func:`solidray.cad_import.occt_mass_properties`):
    where OCCT's two integrators differ, the markdown says by how much and the plot draws
    it as a dotted line: errors below it do not tell which program is off."""
    spread = {k: v for k, v in (spread or {}).items()
              if v > tolerances.REFERENCE_SPREAD_SHOWN}
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    p = os.path.join(out_dir, "convergence.csv")
    with open(p, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in FIELDS})
    paths.append(p)
    p = os.path.join(out_dir, "convergence.md")
    with open(p, "w") as fh:
        if title:
            fh.write(f"# {title}\n\n")
        fh.write("| method | setting | seconds | volume err | centre err | inertia err | "
                 "volume estimate | rays |\n|---|---|---:|---:|---:|---:|---:|---:|\n")
        for r in rows:
            fh.write(f"| {r['method']} | {r['setting']} | {r['seconds']:.3f} | {r['volume']:.2e} | "
                     f"{r['center_of_mass']:.2e} | {r['inertia']:.2e} | {r['estimate_volume']:.2e} | "
                     f"{r['rays']} |\n")
        if spread:
            fh.write("\nOCCT's own spread (its adaptive and plain integrators differ by): "
                     + ", ".join(f"{k} {v:.2e}" for k, v in spread.items())
                     + "; errors below it do not tell which program is off.\n")
    paths.append(p)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    tiny = 1e-17
    for ax, key, label in zip(axes, ("volume", "center_of_mass", "inertia"),
                              ("volume error / V", "centre error / diag", "inertia error / I_max")):
        for method, style in (("solidray", "o-"), ("solidray chip", "s"), ("trimesh on OCCT mesh", "^--")):
            rr = [r for r in rows if r["method"] == method]
            if rr:
                ax.loglog([r["seconds"] for r in rr], [max(r[key], tiny) for r in rr], style,
                          label=method)
        if key in spread:
            ax.axhline(spread[key], color="grey", linestyle=":", label="OCCT's own spread")
        ax.set_xlabel("seconds (after import)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title + " (reference: OCCT BRepGProp)")
    fig.tight_layout()
    p = os.path.join(out_dir, "convergence.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def add_arguments(parser) -> None:
    parser.add_argument("file", help="STEP file")
    parser.add_argument("--out", default="convergence_out", help="output folder")
    parser.add_argument("--solid", default=None, help="solid name (default: the first)")
    parser.add_argument("--max-seconds", type=_positive_float, default=60.0,
                        help="stop each sequence after a run longer than this")
    parser.add_argument("--tolerances", default="1e-1,1e-2,1e-3,3e-4,1e-4,3e-5,1e-5,3e-6,1e-6",
                        help="comma-separated solidray tolerances")


def run(args) -> int:
    import sys

    from .cad_import import load_step
    from .massprops import _model_selection
    model = load_step(args.file, solid=args.solid)
    idx = _model_selection(model, args.solid)[0]
    try:
        tols = tuple(float(x) for x in args.tolerances.split(","))
    except ValueError:
        raise ValueError(f"--tolerances must be comma-separated numbers, got {args.tolerances!r}") from None
    from . import tolerances as _tol
    bad = [t for t in tols if not (math.isfinite(t) and _tol.MASSPROPS_TOLERANCE_MIN <= t < 1.0)]
    if bad:
        raise ValueError(f"--tolerances must be relative tolerances from "
                         f"{_tol.MASSPROPS_TOLERANCE_MIN:g} to below 1, got {bad[0]!r}")
    # The output folder before the work: a run takes minutes before it writes anything
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out {args.out}: cannot make the folder ({exc.strerror})") from None
    if not os.access(args.out, os.W_OK):
        raise ValueError(f"--out {args.out}: the folder is not writable")
    tty = sys.stderr.isatty()
    ref = occt_reference(model, None, 1.0, [idx])[0][0]
    rows = convergence_rows(model, tols, max_seconds=args.max_seconds, solid=idx, reference=ref,
                            progress=(lambda s: print(f"\r{s:60s}", end="", file=sys.stderr))
                            if tty else None)
    if tty:
        print("\r" + " " * 60 + "\r", end="", file=sys.stderr)
    name = os.path.basename(args.file)
    for p in write_outputs(rows, args.out, f"{name}, solid {model.solids[idx].name}",
                           ref["spread"]):
        print(p)
    with open(os.path.join(args.out, "convergence.md")) as fh:
        print(fh.read())
    return 0
