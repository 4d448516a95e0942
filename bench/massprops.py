"""Benchmark of solidray.massprops against OCCT on every models/ part; not a test.

    python bench/massprops.py [--tolerance 1e-6 | --tolerances 1e-4,1e-5,1e-6] [--max-rays N]
                              [--threads T] [--fit REL] [MODEL ...]
    python bench/massprops.py --depths [--tolerance 1e-6] [--max-rays 60000] [MODEL ...]
    python bench/massprops.py --flatten-ab 3 [--tolerance 1e-6] [MODEL ...]
    python bench/massprops.py --estimate-parts [--tolerance 1e-6] [--max-rays N] [MODEL or FILE.step ...]
    python bench/massprops.py --leaf-errors FINE [--tolerance 1e-6] [MODEL ...]
    python bench/massprops.py --unmodelled-groups [--tolerance 1e-6] [MODEL or FILE.step ...]
    python bench/massprops.py --leaf-reference KIND [--sample 20] [MODEL or FILE.step ...]

Per model (after import): seconds, rays, quadtree cells and depth, inconsistent/repaired
rays, and the relative errors against OCCT's BRepGProp (reference.json) next to solidray's
own estimates: volume / V, centre of mass / bbox diagonal, inertia (Frobenius) / largest
principal moment.  ``ok`` says whether the errors meet the targets of issue 5 (1e-6, 1e-6,
1e-5) and ``bound`` whether every estimate is at least the actual error; ``est/err`` is
the smallest ratio of estimate to actual error (how pessimistic the estimate is).  The
target of 2 s per part (after import) is checked in the '<=2s' column; each model is
imported at the fit tolerance each tolerance asks for (``tolerances.fit_tolerance_rel``),
as the CLI does (``--fit REL`` imports at REL instead), and 'import' gives that import's
seconds; 'fit V' and 'fit I' are the fit term's volume and inertia estimates as shares of
the tolerance.  ``--flatten-ab ROUNDS`` times every model with and without the import's
splitting of bowed patches (``cad_import.FLATTEN_SAG_FRACTION``), in turns.  ``--tolerances`` runs each model
at several tolerances (error against rays and seconds).

``--estimate-parts`` splits each model's final inertia estimate (first solid, the
quadrature term) by leaf: leaves charged for hidden structure, leaves with a kink or fold
model, other leaves whose rays do not all agree (no model fits), and uniform leaves; each
part as a share of the quadrature estimate, propagated like the reported one.  For every
part but the modelled one (whose values are more exact than a plain rule across a kink or
fold) it also integrates up to 200 of its leaves again with a 40 x 40 Gauss rule and gives
the estimate over the actual error of their values (volume moment), summed and as the
median per leaf: how pessimistic each part is.

``--leaf-errors FINE`` runs each model at the tolerance and at FINE and takes the sum of
the FINE run's leaves inside each leaf of the first as that leaf's reference value: per
leaf kind (as ``--estimate-parts``) the leaves' volume errors, summed signed and absolute,
against their estimates, and the leaves of largest error.  It is the measurement behind
``tolerances.MASSPROPS_UNMODELLED_LEVELS`` (``--leaf-errors 1e-7 bspline_block``).

``--leaf-reference KIND`` (KIND one of "no model", "kink", "fold", "uniform", "hidden
structure") draws ``--sample`` leaves of that kind at random from each model's run and
integrates each again independently of the quadrature (Gauss across it; along each line
its signature changes found by bisection, each piece integrated with a rule graded
towards both ends): the sum of their estimates over the sum of their actual volume
errors, and how many fall below their error.  Unlike ``--leaf-errors`` it needs no finer
run, whose fold leaves are not exact enough to judge a coarse run's (session 17: a fold
leaf within 2e-12 of this reference, 2.7e-9 off a 1e-8 run's leaves).  About 350 rays per
line, about 17k per leaf: 2-3 s each.

``--unmodelled-groups`` counts, over the cells a run tests that hold rays of several
structures and that no kink or fold model fits, how many structure groups (signatures)
their rays fall in, and for three-group cells the size of the smallest group: the
measurement behind the README's thin-wall finding (``plate_many_holes`` at 1e-6; a
100 x 0.01 mm disc, ``cq.Workplane().circle(50).extrude(0.01)``, at 1e-4).

``--depths`` is the measurement behind ``MASSPROPS_REFINED_DEPTH``: it records every ray
of a full-depth (D = 21) run per model, casts those rays again with each shallow depth D
plus the full-depth re-cast of the rays it leaves in doubt (``repair_config``), and
reports the time of both casts, their ratio, the rays re-cast, and how far each ray's
span sum T0 differs from the full-depth one (max over rays, relative to the box chord,
and rays differing by more than 1e-9 of it).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from solidray.cad_import import load_step  # noqa: E402
from solidray.kernel import KernelConfig  # noqa: E402
from solidray import massprops as _mp  # noqa: E402
from solidray.allhits import build_bvh  # noqa: E402
from solidray.massprops import mass_properties  # noqa: E402
from solidray.tolerances import fit_tolerance_rel  # noqa: E402

REF = json.loads((ROOT / "models" / "reference.json").read_text())


def _model_path(name):
    """A models/ part's STEP file by its name in reference.json, or ``name`` itself as a
    path when it names a STEP file (.step / .stp in any case)."""
    if Path(name).suffix.lower() in (".step", ".stp"):
        return Path(name)
    return ROOT / "models" / REF["models"][name]["file"]


def errors(p, name, diag):
    r = REF["models"][name]["total"]["occt"]
    V, c, I = r["volume"], np.array(r["centre_of_mass"]), np.array(r["inertia_com"])
    lmax = float(np.linalg.eigvalsh(I).max())
    act = (abs(p.volume - V) / V, float(np.linalg.norm(p.center_of_mass - c)) / diag,
           float(np.linalg.norm(p.inertia - I)) / lmax)
    ee = p.error_estimate
    est = (ee["volume"] / V, ee["center_of_mass"] / diag, ee["inertia"] / lmax)
    return act, est


def fit_shares(p, name, diag):
    """The fit term's estimates in the relative forms of :func:`errors`."""
    r = REF["models"][name]["total"]["occt"]
    lmax = float(np.linalg.eigvalsh(np.array(r["inertia_com"])).max())
    f = p.error_estimate["terms"]["fit"]
    return f["volume"] / r["volume"], f["center_of_mass"] / diag, f["inertia"] / lmax


def flatten_ab(names, tol, rounds, threads, max_rays):
    """Each model imported twice, with cad_import's splitting of bowed patches and with it
    off (FLATTEN_SAG_FRACTION = inf), then ``mass_properties`` timed on both in turns."""
    from solidray import cad_import
    print(f"tolerance {tol:g}, {rounds} rounds in turns; seconds after import (median), "
          f"ratio = median over rounds of off / on")
    print(f"{'model':18s} {'P off':>6s} {'P on':>6s} {'s off':>6s} {'s on':>6s} {'off/on':>6s} "
          f"{'rays off':>8s} {'rays on':>8s} {'rep off':>7s} {'rep on':>6s}")
    keep = cad_import.FLATTEN_SAG_FRACTION
    for name in names:
        path = ROOT / "models" / REF["models"][name]["file"]
        try:
            cad_import.FLATTEN_SAG_FRACTION = np.inf
            off = load_step(path, relative_tolerance=fit_tolerance_rel(tol))
        finally:
            cad_import.FLATTEN_SAG_FRACTION = keep
        on = load_step(path, relative_tolerance=fit_tolerance_rel(tol))
        t = np.zeros((rounds, 2))
        res = [None, None]
        for r in range(rounds):
            for i, m in enumerate((off, on)):
                res[i] = mass_properties(m, tol, threads=threads, max_rays=max_rays)
                t[r, i] = res[i].seconds
        med = np.median(t, axis=0)
        print(f"{name:18s} {len(off.patches):6d} {len(on.patches):6d} {med[0]:6.2f} "
              f"{med[1]:6.2f} {np.median(t[:, 0] / t[:, 1]):6.2f} {res[0].total.rays:8d} "
              f"{res[1].total.rays:8d} {res[0].total.repaired_rays:7d} "
              f"{res[1].total.repaired_rays:6d}", flush=True)


def depths(names, tol, max_rays, threads, shallow=(8, 10, 12, 14), full=21):
    """Per-ray comparison of shallow chips (+ full-depth re-cast) with the full-depth chip."""
    print(f"rays of a D={full} run at tolerance {tol:g} (max {max_rays} rays), cast again")
    print(f"{'model':18s} {'rays':>7s} {'D':>3s} {'s D=' + str(full):>8s} {'s D+':>7s} "
          f"{'ratio':>6s} {'re-cast':>7s} {'max dT0/chord':>13s} {'differ':>6s}")
    for name in names:
        model = load_step(ROOT / "models" / REF["models"][name]["file"])
        for k in range(len(model.solids)):
            rec = []
            make = _mp._make_caster

            frames = []

            def recording(*a, **kw):
                cast = make(*a, **kw)
                frames.append(a[0].frame)   # (the solid's own direction: choose_direction)

                def run(ra, rb):
                    rec.append((ra.copy(), rb.copy()))
                    return cast(ra, rb)
                return run
            _mp._make_caster = recording
            try:
                mass_properties(model, tol, solid=k, max_rays=max_rays, threads=threads,
                                config=KernelConfig(max_depth=full))
            finally:
                _mp._make_caster = make
            a = np.concatenate([r[0] for r in rec])
            b = np.concatenate([r[1] for r in rec])
            sm = model.solid_model(k)
            frame = _mp.ray_frame(sm.patches.control_points, frames[0].axes[2])
            one = _mp._Solid1(sm, sm.patches, frame,
                              build_bvh(sm.patches.control_points, direction=frame.axes[2]))
            t0 = time.perf_counter()
            ref = make(one, KernelConfig(max_depth=full), True, threads)(a, b)
            t_full = time.perf_counter() - t0
            chord = frame.t_hi - frame.t_lo
            for D in shallow:
                t0 = time.perf_counter()
                got = make(one, KernelConfig(max_depth=D), True, threads,
                           KernelConfig(max_depth=full))(a, b)
                t_d = time.perf_counter() - t0
                # re-cast: the rays found inconsistent (repaired or not) and the suspect ones
                recast = got.repaired + got.inconsistent + got.deepened
                dT = np.abs(got.T[:, 0] - ref.T[:, 0]) / chord
                label = name if len(model.solids) == 1 else f"{name}[{k}]"
                print(f"{label:18s} {a.size:7d} {D:3d} {t_full:8.2f} {t_d:7.2f} "
                      f"{t_full / t_d:6.2f} {recast:7d} {dT.max():13.2e} "
                      f"{int((dT > 1e-9).sum()):6d}", flush=True)


LEAF_KINDS = ("hidden structure", "kink/fold model", "no model", "uniform")


def _leaf_kinds(q):
    """Each leaf's kind in :data:`LEAF_KINDS`: charged for hidden structure; else uniform;
    else with a kink or fold model; else none fits."""
    return np.where(q.leaf_hidden, LEAF_KINDS[0],
                    np.where(q.leaf_uniform, LEAF_KINDS[3],
                             np.where(q.leaf_model > 0, LEAF_KINDS[1], LEAF_KINDS[2])))


def estimate_parts(names, tol, max_rays, threads, fine=40, sample=200):
    """The ``--estimate-parts`` table (see the module's docstring)."""
    print(f"tolerance {tol:g}; shares of the quadrature's inertia estimate by leaf kind; "
          f"est/act: estimate over actual error of the leaves' volume values against a "
          f"{fine}x{fine} Gauss rule per leaf ({sample} leaves at most), summed and median")
    print(f"{'model':18s} {'rays':>8s} {'I est':>8s} {'kind':17s} {'leaves':>6s} "
          f"{'share':>6s} {'est/act':>8s} {'median':>8s}")
    gx, gw = _mp._gauss(fine)
    px, py = np.repeat(gx, fine), np.tile(gx, fine)
    pw = np.repeat(gw, fine) * np.tile(gw, fine)
    rng = np.random.default_rng(0)
    for name in names:
        path = _model_path(name)
        frame, cast, q = _mp._quadrature(path, tol, max_rays=max_rays, threads=threads)
        name = Path(name).stem[:18] if name not in REF["models"] else name
        imax = _mp._moment_scales(q.moments, frame, False)[4]

        def inertia(dm):
            return _mp.moments_to_properties(q.moments, frame, 1.0, dm)["inertia_err"] / imax

        total = inertia(q.errors["quadrature"])
        lv, ci, cj, nx, ny = q.leaves
        span = frame.hi - frame.lo
        ha, hb = span[0] / (nx * 2.0 ** lv), span[1] / (ny * 2.0 ** lv)
        a0, b0 = frame.lo[0] + ci * ha, frame.lo[1] + cj * hb
        kind = _leaf_kinds(q)
        for row, label in enumerate(LEAF_KINDS):
            idx = np.flatnonzero(kind == label)
            share = inertia(q.leaf_errors[idx].sum(axis=0)) / total if idx.size else 0.0
            summed = med = float("nan")
            # (a modelled leaf's value is more exact than a plain 40 x 40 rule across its
            # kink or fold: no check there)
            if idx.size and label != "kink/fold model":
                pick = np.sort(rng.choice(idx, min(sample, idx.size), replace=False))
                a = (a0[pick, None] + px[None] * ha[pick, None]).ravel()
                b = (b0[pick, None] + py[None] * hb[pick, None]).ravel()
                w = np.outer(ha[pick] * hb[pick], pw).ravel()
                ref = (cast(a, b).T[:, 0] * w).reshape(pick.size, -1).sum(axis=1)
                act = np.abs(q.leaf_values[pick, 0] - ref)
                est = q.leaf_errors[pick, 0]
                summed = est.sum() / act.sum()
                med = float(np.median(est / np.maximum(act, np.finfo(float).tiny)))
            head = f"{name:18s} {q.rays:8d} {total / tol:8.3g}" if row == 0 else " " * 36
            print(f"{head} {label:17s} {idx.size:6d} {share:6.0%} {summed:8.3g} {med:8.3g}",
                  flush=True)




def leaf_errors(names, tol, fine, max_rays, threads, top=5):
    """The ``--leaf-errors FINE`` table (see the module's docstring)."""
    print(f"tolerance {tol:g} against {fine:g}: per leaf kind of the {tol:g} run, the actual "
          f"error of the leaves' volume values (the {fine:g} run's leaves inside each) and "
          f"their estimates, relative to V; then the {top} leaves of largest error")
    print(f"{'model':18s} {'kind':17s} {'leaves':>6s} {'sum err':>9s} {'sum |err|':>9s} "
          f"{'sum est':>9s}")
    for name in names:
        path = ROOT / "models" / REF["models"][name]["file"]
        V = REF["models"][name]["total"]["occt"]["volume"]
        _, _, qc = _mp._quadrature(path, tol, max_rays=max_rays, threads=threads)
        _, _, qf = _mp._quadrature(path, fine, max_rays=max(max_rays or 0, 4_000_000),
                                   threads=threads)
        lc, ic, jc, nx, ny = qc.leaves
        row = {(int(a), int(b), int(c)): k for k, (a, b, c) in enumerate(zip(lc, ic, jc))}
        ref = np.zeros(lc.shape[0])
        covered = np.zeros(lc.shape[0], bool)
        for l, i, j, v in zip(*qf.leaves[:3], qf.leaf_values[:, 0]):
            # the coarse leaf holding this fine leaf (the quadtrees share the base grid;
            # a fine leaf coarser than the coarse run's leaves there is left out)
            for up in range(int(l) + 1):
                k = row.get((int(l) - up, int(i) >> up, int(j) >> up))
                if k is not None:
                    ref[k] += v
                    covered[k] = True
                    break
        err = np.where(covered, qc.leaf_values[:, 0] - ref, 0.0) / V
        est = qc.leaf_errors[:, 0] / V
        kind = _leaf_kinds(qc)
        print(f"{name:18s} {'all':17s} {lc.size:6d} {err.sum():9.2e} {np.abs(err).sum():9.2e} "
              f"{est.sum():9.2e}  (volume error {(qc.moments[0] - V) / V:.2e}, "
              f"{fine:g} run {(qf.moments[0] - V) / V:.2e})")
        for label in LEAF_KINDS:
            sel = kind == label
            print(f"{'':18s} {label:17s} {int(sel.sum()):6d} {err[sel].sum():9.2e} "
                  f"{np.abs(err[sel]).sum():9.2e} {est[sel].sum():9.2e}")
        for k in np.argsort(-np.abs(err), kind="stable")[:top]:
            print(f"{'':18s}   leaf level {lc[k]} ({ic[k]}, {jc[k]}) of {nx} x {ny}, "
                  f"{kind[k]}: error {err[k]:+.2e}, estimate {est[k]:.2e}", flush=True)


def unmodelled_groups(names, tol, max_rays, threads):
    """The ``--unmodelled-groups`` table (see the module's docstring)."""
    import collections
    print(f"tolerance {tol:g}; cells tested that no kink or fold model fits, by the number "
          f"of structure groups of their rays (-1: holds an inconsistent ray)")
    for name in names:
        path = _model_path(name)
        groups, smallest = collections.Counter(), collections.Counter()
        correct = _mp._singular_corrections

        def counting(ra, rb, T, sig, nc, faces, *rest, **kw):
            out = correct(ra, rb, T, sig, nc, faces, *rest, **kw)
            for k in np.flatnonzero(out[3] == 0):
                u, c = np.unique(sig[k], return_counts=True)
                groups[-1 if (u == -1).any() else len(u)] += 1
                if len(u) == 3:
                    smallest[int(c.min())] += 1
            return out
        _mp._singular_corrections = counting
        try:
            _, _, q = _mp._quadrature(path, tol, max_rays=max_rays, threads=threads)
        finally:
            _mp._singular_corrections = correct
        print(f"{Path(name).stem:18s} {q.rays} rays, converged {q.converged}; groups: "
              + ", ".join(f"{g}: {c}" for g, c in sorted(groups.items()))
              + "; three-group cells by smallest group: "
              + ", ".join(f"{g}: {c}" for g, c in sorted(smallest.items())[:6]), flush=True)


REFERENCE_KINDS = ("no model", "kink", "fold", "uniform", "hidden structure")


def _cell_reference(cast, a0, ha, b0, hb, na=48, nb=257, ng=24, bisect=48):
    """The volume moment of one cell from its caster, independently of the quadrature: Gauss
    in a (``na`` nodes); along each line every signature change (on ``nb`` samples, then
    ``bisect`` bisections) cuts [b0, b0 + hb], and each piece is integrated with an
    ``ng``-point rule graded towards both ends (b = e0 + (e1 - e0)(3u^2 - 2u^3): a square
    root's or a kink's end is then smooth in u)."""
    ga, gwa = np.polynomial.legendre.leggauss(na)
    gs, gws = np.polynomial.legendre.leggauss(ng)
    u, wu = (gs + 1) / 2, gws / 2
    tot = 0.0
    for xa, wa in zip(ga, gwa):
        a = a0 + (xa + 1) / 2 * ha
        bb = np.linspace(b0, b0 + hb, nb)
        sg = cast(np.full(nb, a), bb).sig
        edges = [b0]
        for t in np.flatnonzero(np.diff(sg) != 0):
            lo, hi = bb[t], bb[t + 1]
            for _ in range(bisect):
                m = 0.5 * (lo + hi)
                if cast(np.array([a]), np.array([m])).sig[0] == sg[t]:
                    lo = m
                else:
                    hi = m
            edges.append(0.5 * (lo + hi))
        edges.append(b0 + hb)
        s = 0.0
        for e0, e1 in zip(edges[:-1], edges[1:]):
            if e1 <= e0:
                continue
            bq = e0 + (e1 - e0) * (3 * u ** 2 - 2 * u ** 3)
            jac = (e1 - e0) * (6 * u - 6 * u ** 2)
            s += np.sum(cast(np.full(bq.size, a), bq).T[:, 0] * jac * wu)
        tot += s * wa * ha / 2
    return tot


def leaf_reference(names, tol, kind, sample, max_rays, threads, seed=1):
    """The ``--leaf-reference KIND`` table (see the module's docstring)."""
    print(f"tolerance {tol:g}; {sample} leaves of kind '{kind}' drawn at random (seed {seed}), "
          f"each against an independent reference of its volume moment")
    rng = np.random.default_rng(seed)
    for name in names:
        path = _model_path(name)
        frame, cast, q = _mp._quadrature(path, tol, max_rays=max_rays, threads=threads)
        lv, ci, cj, nx, ny = q.leaves
        kinds = np.where(q.leaf_hidden, "hidden structure", np.where(
            q.leaf_uniform, "uniform", np.where(q.leaf_model == 1, "kink", np.where(
                q.leaf_model == 2, "fold", "no model"))))
        idx = np.flatnonzero(kinds == kind)
        pick = rng.choice(idx, min(sample, idx.size), replace=False) if idx.size else idx
        span = frame.hi - frame.lo
        err, est = [], []
        for k in pick:
            ha, hb = span[0] / (nx * 2.0 ** lv[k]), span[1] / (ny * 2.0 ** lv[k])
            ref = _cell_reference(cast, frame.lo[0] + ci[k] * ha, ha,
                                  frame.lo[1] + cj[k] * hb, hb)
            err.append(abs(q.leaf_values[k, 0] - ref))
            est.append(q.leaf_errors[k, 0])
        err, est = np.array(err), np.array(est)
        if not pick.size:
            print(f"{Path(name).stem:18s} no '{kind}' leaves", flush=True)
            continue
        print(f"{Path(name).stem:18s} {pick.size} of {idx.size} leaves: sum est / sum |err| "
              f"{est.sum() / max(err.sum(), 1e-300):.3g}; leaves under their error "
              f"{int((err > est).sum())}, the worst by {np.max(err / np.maximum(est, 1e-300)):.3g}x",
              flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="*")
    ap.add_argument("--tolerance", type=float, default=1e-6)
    ap.add_argument("--tolerances", default=None, help="comma-separated list (overrides)")
    ap.add_argument("--max-rays", type=int, default=None, help="ray budget per solid")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--depths", action="store_true", help="measure the chip depth instead")
    ap.add_argument("--fit", type=float, default=None,
                    help="import at this relative fit tolerance instead of the tolerance's")
    ap.add_argument("--flatten-ab", type=int, default=0, metavar="ROUNDS",
                    help="time each model with and without cad_import's splitting of bowed "
                         "patches, in turns, ROUNDS rounds, instead")
    ap.add_argument("--estimate-parts", action="store_true",
                    help="split each model's inertia estimate by leaf kind instead")
    ap.add_argument("--leaf-errors", type=float, default=None, metavar="FINE",
                    help="each leaf's actual error against a run at tolerance FINE instead")
    ap.add_argument("--leaf-reference", default=None, metavar="KIND",
                    choices=("no model", "kink", "fold", "uniform", "hidden structure"),
                    help="leaves of this kind against an independent reference instead")
    ap.add_argument("--sample", type=int, default=20, help="leaves for --leaf-reference")
    ap.add_argument("--unmodelled-groups", action="store_true",
                    help="count the structure groups of cells no model fits instead")
    args = ap.parse_args(argv)
    names = args.models or sorted(REF["models"])
    warm = load_step(ROOT / "models" / REF["models"]["cylinder"]["file"])
    mass_properties(warm, 1e-1)   # numba cache, thread pool
    if args.depths:
        depths(names, args.tolerance, args.max_rays or 60_000, args.threads)
        return
    if args.estimate_parts:
        estimate_parts(names, args.tolerance, args.max_rays, args.threads)
        return
    if args.unmodelled_groups:
        unmodelled_groups(names, args.tolerance, args.max_rays, args.threads)
        return
    if args.leaf_reference is not None:
        leaf_reference(names, args.tolerance, args.leaf_reference, args.sample,
                       args.max_rays, args.threads)
        return
    if args.leaf_errors is not None:
        leaf_errors(names, args.tolerance, args.leaf_errors, args.max_rays, args.threads)
        return
    if args.flatten_ab:
        flatten_ab(names, args.tolerance, args.flatten_ab, args.threads, args.max_rays)
        return
    tols = ([float(x) for x in args.tolerances.split(",")] if args.tolerances
            else [args.tolerance])
    print(f"tolerance {', '.join(f'{t:g}' for t in tols)}; errors relative (volume/V, "
          f"centre/diag, inertia/I_max); targets 1e-6, 1e-6, 1e-5 and 2 s")
    head = (f"{'model':18s} {'tol':>6s} {'P':>5s} {'s':>7s} {'rays':>8s} {'cells':>6s} "
            f"{'lvl':>3s} {'inc/rep':>7s} {'vol err':>8s} {'(est)':>8s} {'com err':>8s} "
            f"{'(est)':>8s} {'I err':>8s} {'(est)':>8s} {'est/err':>7s} {'ok':>3s} "
            f"{'bound':>5s} {'<=2s':>4s} {'import':>6s} {'fit V':>7s} {'fit I':>7s}")
    print(head)
    print("-" * len(head))
    for name in names:
        imported = {}
        for tol in tols:
            # imported at the fit tolerance this tolerance asks for, as the CLI does
            rel = fit_tolerance_rel(tol) if args.fit is None else args.fit
            if rel not in imported:
                t0 = time.perf_counter()
                imported[rel] = (load_step(ROOT / "models" / REF["models"][name]["file"],
                                           relative_tolerance=rel), time.perf_counter() - t0)
            model, t_imp = imported[rel]
            t0 = time.perf_counter()
            mp = mass_properties(model, tol, threads=args.threads, max_rays=args.max_rays)
            sec = time.perf_counter() - t0
            p = mp.total
            act, est = errors(p, name, model.length_scale)
            fit = fit_shares(p, name, model.length_scale)
            ok = act[0] <= 1e-6 and act[1] <= 1e-6 and act[2] <= 1e-5
            bound = all(a <= e for a, e in zip(act, est))
            ratio = min(e / a if a > 0 else np.inf for a, e in zip(act, est))
            conv = "" if p.converged else " (not converged)"
            print(f"{name:18s} {tol:6.0e} {p.patches:5d} {sec:7.2f} {p.rays:8d} {p.cells:6d} "
                  f"{p.max_level:3d} {p.inconsistent_rays:3d}/{p.repaired_rays:<3d} "
                  f"{act[0]:8.1e} {est[0]:8.1e} {act[1]:8.1e} {est[1]:8.1e} {act[2]:8.1e} "
                  f"{est[2]:8.1e} {ratio:7.3g} {'yes' if ok else 'no':>3s} "
                  f"{'yes' if bound else 'NO':>5s} {'yes' if sec <= 2 else 'no':>4s} "
                  f"{t_imp:6.2f} {fit[0] / tol:7.3f} {fit[2] / tol:7.3f}{conv}",
                  flush=True)


if __name__ == "__main__":
    main()
