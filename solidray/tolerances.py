"""Every numerical tolerance of solidray, in one place, each scaled by the model.

solidray avoids bare epsilons.  Where a bound can be derived (the kernel's fixed-point
rounding, floating-point slab tests) it is derived in the code that needs it, and the
derivation is written next to it.  What is left is a *choice*, listed here with the
reason for its value.  All lengths are relative: a quantity called ``*_rel`` is multiplied
by the model's length scale (the diagonal of its bounding box) before use, so a part in
micrometres and a part in kilometres behave the same.

Numba freezes module globals at compile time, so compiled kernels never read this module:
the host code reads it and passes the numbers in as arguments.
"""
from __future__ import annotations

import numpy as np

#: Unit round-off of float64 (2**-53).
UNIT_ROUNDOFF = float(np.finfo(np.float64).eps) / 2.0


def gamma(n: int) -> float:
    """Higham's gamma_n = n u / (1 - n u): bound on the relative error of n float64 operations."""
    return n * UNIT_ROUNDOFF / (1.0 - n * UNIT_ROUNDOFF)


#: The float64 range the chip's host arithmetic stays in (``allhits.check_range``; bad
#: input beyond it is refused, never turned into inf or NaN).  The frame changes and the
#: rounding bounds multiply and sum coordinates (a 3-term dot product of squares is the
#: largest), so no coordinate of a control point or a ray origin may exceed
#: COORDINATE_MAX = 2**480 (~3e144): its square times 16 stays below 2**1000.  A patch's
#: grid unit is 2**(L+G) over its extent (L+G <= 48) and a ray origin's grid coordinates
#: are its distance times that unit, so a non-zero patch extent may not be below
#: PATCH_EXTENT_MIN = 2**-900 (~1e-271), and the largest coordinate over the smallest
#: non-zero extent may not exceed COORDINATE_RANGE_MAX = 2**900.  Measured before the
#: check (session 11): a bulged unit patch scaled by 1e154 gave 1024 results per ray
#: instead of 1 (a square overflowed); scaled by 1e-300, a NaN t_out (its grid unit was
#: inf); a ray origin 1e300 from a unit patch, results with t_in 0 and t_out inf.
COORDINATE_MAX = 2.0 ** 480
PATCH_EXTENT_MIN = 2.0 ** -900
COORDINATE_RANGE_MAX = 2.0 ** 900

#: Largest |coordinate| :func:`solidray.grouping.spans` takes: its normals and Newton steps
#: use products of four coordinates (|S_u x S_v|^2), so 2**240 (~1.8e72) keeps them below
#: 2**960.  Measured before the check (session 11): a bulged cube scaled by 1e80 gave a ray
#: through it no span and no inconsistent ray (a silent empty answer); 1e77 was still right.
SPANS_COORDINATE_MAX = 2.0 ** 240

#: Farthest a ray's origin may be from the model's control-point box, in box diagonals.
#: float64 places a ray at distance L from its origin only to about L 2**-53, so from
#: 2**40 diagonals away its crossings are known to 1.2e-4 of the model at best.  Measured
#: before the check (session 14, a helper's hunt): from 1e9 diagonals spans were 5e-6 to
#: 2e-5 mm off on a 14 mm sphere, from 2e13 its chord was 10-35% off, and from 5e14 there
#: was no span at all, with no inconsistent ray (a silent empty answer).
SPANS_ORIGIN_DISTANCE_MAX_REL = 2.0 ** 40

#: Model sizes (box diagonal) and |coordinates| :func:`solidray.massprops.mass_properties`
#: takes: its moments reach the fifth power of the size (inertia ~ V L^2), the
#: parallel-axis shifts V |x|^2, and their error norms square those (L^10), so sizes in
#: [2**-96, 2**96] (~1.3e-29 .. 7.9e28) and coordinates up to 2**96 keep every moment and
#: norm a normal float64.  Measured before the check (session 11): a bulged cube scaled by
#: 1e40 overflowed the inertia error's Frobenius norm (a RuntimeWarning, an inf estimate),
#: by 1e140 its volume; by 1e-260 the volume underflowed to 0 (a NaN relative error).
MASSPROPS_LENGTH_MIN = 2.0 ** -96
MASSPROPS_LENGTH_MAX = 2.0 ** 96


def length_scale(points) -> float:
    """Diagonal of the axis-aligned bounding box of ``points`` ((..., 3) float).

    This is the length every relative tolerance of a model is multiplied by.  A model that
    is a single point gets its largest absolute coordinate (or 1 when that is 0) so that the
    scaled tolerances never vanish.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.size == 0:
        return 1.0
    lo, hi = point_bounds(p)
    diag = float(np.linalg.norm(hi - lo))
    if diag > 0.0:
        return diag
    big = float(np.abs(p).max())
    return big if big > 0.0 else 1.0


def point_bounds(points):
    """``(lo (k,), hi (k,))``: the smallest and largest coordinates of ``points`` ((n, k)
    float, n >= 1), exactly as ``points.min(axis=0)``, ``points.max(axis=0)``, through a
    transposed copy: numpy reduces the long axis of an (n, 3) array ~9x slower (480k
    points, those of 30k patches: 16 ms against 1.8 ms per reduction)."""
    t = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)
    return t.min(axis=1), t.max(axis=1)


#: Relative fit tolerance for turning CAD surfaces into bicubic Bezier patches when the
#: caller does not give one: 1e-7 of the model's diagonal.  A surface error delta changes a
#: volume by about area * delta, i.e. relatively by ~3 delta / size for compact parts, so
#: 1e-7 keeps the fit below the default 1e-6 mass-property tolerance with margin.
FIT_TOLERANCE_REL = 1e-7

#: When mass properties import the STEP file themselves (``mass_properties(path)``, the
#: ``solidray massprops`` and ``convergence`` commands), the relative fit tolerance follows
#: the requested mass-property tolerance instead: this many times it (see
#: :func:`fit_tolerance_rel`).  The fit term is about area x fit error, times r^2 for the
#: inertia (the surface lies at the solid's largest radii): relative to the volume that is
#: the relative fit tolerance times diag x A / V (10-60 for compact to thin parts), and a
#: few times more for the inertia.  Measured at tolerance 1e-6 on models/ with ``python
#: bench/massprops.py`` (fit 1e-8) and ``... --fit 1e-7`` (its 'fit V', 'fit I' columns):
#: at 1e-8 the fit term is at most 0.14 of the tolerance for the volume (torus) and 0.51
#: for the inertia (cone; 0.22 or less for the rest); at the fixed 1e-7 it was up to 0.96
#: and 1.43 (cone 2.9), which left the quadrature only MASSPROPS_QUADRATURE_FLOOR and
#: could not meet the tolerance at all.
FIT_PER_MASS_TOLERANCE = 1e-2

#: Bounds of that relative fit tolerance.  Below 1e-10 the twist's finite differences
#: (TWIST_FD_STEP_REL: error ~eps^(2/3) ~ 4e-11 of the surface's size) dominate the
#: measured fit error, so finer fits may not converge.  Above, it is never looser than
#: the default FIT_TOLERANCE_REL: a looser fit saves little (importing models/ at 1e-7
#: takes 0.03-0.6 s) while at coarse tolerances the quadrature's forced structure
#: refinement already casts ~20k rays and reaches errors far below the tolerance, which
#: a loose fit would throw away (measured with ``solidray convergence``: the cylinder at
#: tolerance 1e-2 had a volume error of 2.7e-4 with a 1e-4 fit, 4e-5 with 1e-7).
FIT_TOLERANCE_MIN_REL = 1e-10
FIT_TOLERANCE_MAX_REL = FIT_TOLERANCE_REL


def fit_tolerance_rel(mass_tolerance: float) -> float:
    """Relative fit tolerance (of the model's diagonal) for a mass-property tolerance:
    ``FIT_PER_MASS_TOLERANCE * mass_tolerance`` within ``[FIT_TOLERANCE_MIN_REL,
    FIT_TOLERANCE_MAX_REL]`` (1e-8 at the default 1e-6, the default 1e-7 from 1e-5 up)."""
    return float(min(FIT_TOLERANCE_MAX_REL,
                     max(FIT_TOLERANCE_MIN_REL, FIT_PER_MASS_TOLERANCE * float(mass_tolerance))))


# --- CAD import (solidray.cad_import) ----------------------------------------------------
# The fit tolerance above is absolute once multiplied by the length scale; the constants
# below are fractions of that absolute fit tolerance (or of a parameter range), so they
# scale with the model too.

#: The bicubic fit of a non-exact face is refined until the error measured on its own
#: samples (a 5 x 5 grid per patch) is at most this fraction of the fit tolerance.  The
#: margin covers maxima between the samples: for a smooth surface the Hermite error is
#: ~ s^2 (1-s)^2 t^2 (1-t)^2-shaped per patch and the 1/2 sample sits on its peak, so the
#: denser re-measurement (tests) stays below the tolerance itself.
FIT_TARGET_FRACTION = 0.5

#: Trim loops are polylines in (u, v).  Each pcurve is bisected until the surface point of
#: every chord's midpoint and quarter points lies within this fraction of the fit tolerance
#: of the surface point of the true curve: the chord error is measured in 3D, not guessed.
TRIM_CHORD_FRACTION = 0.5

#: A hit whose (u, v) lies within this many fit tolerances (measured in 3D through the
#: face's largest |dS/du|, |dS/dv|) of a trim loop counts as on the boundary, i.e. inside:
#: both faces sharing the edge keep it and grouping merges the pair.  One tolerance is the
#: size of the fit error that already makes the exact edge position uncertain.
TRIM_BAND_FACTOR = 1.0

#: Patch-grid edges that coincide within this fraction of the fit tolerance (the two sides
#: of a seam, all points of a degenerate edge such as a sphere pole or cone apex) are made
#: bitwise identical, so no crack is left for a ray to leak through.  Roundoff in OCCT's
#: evaluation at those edges is ~1e-16 of the coordinates; the snap moves points by at most
#: this much, which the measured fit error then includes.
SEAM_SNAP_FRACTION = 1e-3

#: Rational B-spline/Bezier weights that agree to this relative spread are treated as a
#: polynomial surface (exact path): STEP writers store weights with 13-17 digits, so a
#: "rational" surface with all weights 1.0 is common.  A spread of 1e-12 changes points by
#: ~1e-12 relative, far below any fit tolerance.
WEIGHT_EQUAL_REL = 1e-12

#: Knots/breakpoints closer than this fraction of the face's parameter range are merged
#: (as is the parametric tolerance passed to OCCT's Bezier extraction): closer ones only
#: produce sliver patches.
KNOT_MERGE_REL = 1e-9

#: Central-difference step (fraction of the face's v-range) for the twist S_uv where OCCT
#: gives no second derivatives: the truncation error ~h^2 and the rounding error ~eps/h
#: balance near eps^(1/3) ~ 6e-6; the resulting fit error is measured, not assumed.
TWIST_FD_STEP_REL = 1e-5

# --- grouping (solidray.grouping) ----------------------------------------------------

#: A result whose exact outward normal n and unit direction d have |n . d| at most this is
#: *grazing*: it does not tell which side of the surface the ray is on.  At 1e-9 the sign of
#: n . d, computed in float64 from exact patch derivatives (relative error ~1e-15), is
#: still certain, while a ray lying in a face (n . d = 0 up to rounding) is recognised.
GRAZING_COS = 1e-9

#: |Su x Sv| below this fraction of |Su| |Sv| is a degenerate point (a sphere pole, a cone
#: apex, a collapsed edge): the normal there comes from the chip's corner control points.
DEGENERATE_NORMAL_REL = 1e-12

#: Newton steps polishing each intersection from the chip's averages (quadratic
#: convergence from ~2**-21 reaches float64 round-off in 2-3 steps; 6 leave margin).
NEWTON_STEPS = 6

#: ...but Newton stops after a step this small (in u and v, and in t relative to the
#: patch's size): the error after it is about C s**2 (C the patch's second over first
#: derivative, O(1) in parameter units), 1e-18 here, below round-off, so further steps
#: only wander in round-off (session 10, with a scratch copy of the loop that counted its
#: steps, on the sphere at 1e-5: the third step's median is 2.7e-14 and 95% of
#: intersections ran all 6 steps, none reaching a fixed point).
NEWTON_STEP_STOP = 1e-9

#: A polished root is accepted when |S(u, v) - o - t d| is below this fraction of its
#: patch's size (float64 evaluation of a cubic reaches ~1e-15; 1e-10 rejects the
#: non-converged, e.g. at tangencies where the chip's average is kept instead).
NEWTON_RESIDUAL_REL = 1e-10

#: ...plus the residual's own round-off, which no Newton step can go below: evaluating
#: S(u, v) (Bernstein weights, 4 x 4 products and sums: gamma_16 of the patch's largest
#: |coordinate| M, the weights being non-negative and summing to 1) and subtracting
#: o + t d (gamma_3 more, of M + |o| + |t|) leaves each component within
#: gamma_19 (M + |o|_inf + |t|), the norm within sqrt(3) times that: this constant, a
#: rounded-up sqrt(3) gamma_19, times (M + |o|_inf + |t|).  It matters only far from the
#: origin: a 17 mm part 3e5 mm out has 0.38 mm patches whose 1e-10 is 3.8e-11 mm, below
#: the ~1e-10 mm that round-off leaves there, so every root was rejected as unconverged
#: and the part refused as inconsistent (found by a helper's STEP hunt, session 12).
NEWTON_ROUNDOFF = 40 * 2.0 ** -53

#: An inconsistent ray is re-cast at most this many times, each time from an origin moved
#: across the ray by NUDGE_REL * k of the model's length scale (k = 1, 2, ...).
REPAIR_ATTEMPTS = 2

#: 1e-7 of the model: far above the chip's resolution (2**-24 of a patch, so the nudged
#: ray really is another ray) and small enough that a quadrature point moved by it
#: changes a smooth integrand by a relative ~1e-7.
NUDGE_REL = 1e-7

#: A degenerate edge (a pole) whose face's boundary reaches farther than this fraction of
#: the solid's diagonal from its vertex is a real edge the file has mislabelled, and the
#: shell is open there
#: (``cad_import.false_pole``: the solid is skipped, as one with free edges is); nearer,
#: the spread is charged as an edge gap (the 'gaps' term).  1e-6: a pole is a point to
#: round-off (measured: at most 1e-11 mm, models/cone.step's apex, on models/ and
#: shared/step), and a hole narrower than 1e-6 of the solid is below what the default
#: tolerance resolves.  Found on a FreeCAD (OCCT 7.1) export of a drawing pin, whose blind
#: hole's 0.52 mm top circle is marked degenerate, with no face closing the hole (3.7e-2
#: of the solid; OCCT's reader widened the vertex's tolerance to 0.52 mm to match, and
#: BRepCheck passes it): the rays into the hole crossed the surface inconsistently, and
#: whether the share of the plane they covered passed MASSPROPS_INCONSISTENT_AREA
#: depended on the refinement (refused at 0.055 in one run, 0.31 of the rays inconsistent
#: and a result of +-90 mm^3 on 1.8 in another).
POLE_OPEN_REL = 1e-6

#: OCCT's two integrators (``cad_import.occt_mass_properties``: plain Gauss and adaptive,
#: Eps 1e-12 per face) agree to about the adaptive one's Eps where both are right: on the
#: analytic models of models/ at most 3.8e-14 in volume (torus) and 2.2e-11 in inertia
#: (torus; 1.9e-11 cone).  A relative spread at most this, 1e-9 (a thousandth of the
#: tightest accuracy target), says nothing of the reference, and the table and
#: ``solidray convergence`` leave it out (the JSON keeps every spread).
REFERENCE_SPREAD_SHOWN = 1e-9

#: Raw patches (no faces given) whose normals along a shared boundary curve agree within
#: this angle (radians) form one face for the quadrature (``massprops._own_faces``): it
#: tells structure by the faces a cell's rays cross.  Measured: smooth surfaces' shared
#: boundaries agree to 3.3e-8 (arccos's own resolution; the spheres, the torus and the
#: NURBS sphere of models/ as raw arrays, tests/solids.torus), a cube's edges are 1.57, the
#: bulged cube's 0.77.  A crease under 1e-4 is taken as smooth: the cells' rule
#: differences see it as curvature.
RAW_FACE_SMOOTH_ANGLE = 1e-4

#: Neighbouring patches of a patch set meet to within round-off: a polished root up to
#: this fraction of the length scale beyond a patch's edge still counts as on the patch
#: (1e-12: far above float64 evaluation error ~1e-15, far below any real crack).  A model
#: imported from CAD uses its fit tolerance instead, since its faces are fitted apart.
EDGE_BAND_REL = 1e-12


# --- mass properties (solidray.massprops) ---------------------------------------------

#: What the quadrature over the ray grid may use of the requested tolerance is what the
#: budget terms known before casting (the fit term, propagated to volume, centre and
#: inertia like the reported estimate) leave, less this margin for the terms measured
#: while casting that are small by construction (Newton residuals ~1e-9 relative; they
#: and the inconsistent-ray charges are inside the stopping test anyway) and for the
#: first-order propagation (a sum of bounds is propagated as at most the sum of the
#: propagated bounds).
MASSPROPS_BUDGET_MARGIN = 0.1

#: ...but never less than this share of the tolerance: a part whose fit term alone nearly
#: uses the tolerance (torus: 0.96 of 1e-6) would otherwise refine without end.  Its
#: total estimate then exceeds the tolerance, and mass_properties warns.  Where the terms
#: known up front exceed the tolerance (r times it: a sewn CAD model's gaps), the floor is
#: this share of them, r times the tolerance: refining below what the model itself defines
#: only chased the rays that slip through its gaps to the ray budget (a cylinder with a
#: 2.5e-3 mm gap at its rims, r = 6.4 at 1e-4: 1.04M rays, 182k of them inconsistent).
MASSPROPS_QUADRATURE_FLOOR = 0.25

#: A leaf's value is the sum of its four children's rules, and |Q_cell - sum Q_children|
#: measures the *parent's* error.  With the children's error r times the parent's, the
#: children's is r / (1 - r) of the measured difference.  r is set by the worst
#: singularity a cell can hold with the ray direction generic (no face parallel to it, so
#: the chord is continuous): a fold (silhouette, chord ~ sqrt(distance)) in 2 of the 4
#: children, r = 2 * 2**-2.5 = 0.354, r / (1 - r) = 0.547.  A kink (projected edge) has
#: r = 1/4 and smooth cells r = 1/64, so they are overcharged.  Measured against OCCT
#: (bench/massprops.py, tolerances 1e-3..1e-5, 16 models) the estimates stay 5-50x above
#: the actual errors with this factor.
MASSPROPS_CHILD_ERROR_FACTOR = 0.55

#: ...and for a cell that holds a step (two structure groups whose chords do not meet: a
#: wall along the rays, which massprops.choose_direction turns away from where it is much
#: of a solid's surface, but a small one, or one along a direction given, remains): the
#: chord jumps, the error is the band between the groups, and of it two of the four
#: children hold half each, r = 1/2, r / (1 - r) = 1.  (Session
#: 13: a sealed void along the rays straddled by them came out 1.07x its estimate with
#: 0.55.)
MASSPROPS_STEP_ERROR_FACTOR = 1.0

#: A lazy leaf (massprops.integrate_rays): a new child cell whose own 3 x 3 rays and four
#: corners all see one structure is valued by its own rule, without casting its children,
#: once it is 2**-MASSPROPS_LAZY_LEVELS of the plane or finer (coarser ones are tested as
#: every other cell: their children cast).  Its error is charged as this factor times the
#: difference between its 3 x 3 rule (degree 5) and its corners-and-centre rule (degree 3),
#: which measures the lower degree's error, above the 3 x 3 rule's where the chord is
#: smooth; a lazy leaf whose charge matters is tested like any other (its children cast);
#: one that a ray on its boundary sees another structure in is charged for it as any leaf
#: is (the widest gap between its own rows, 0.387 of it), and tested regardless while its
#: rays are coarser than MASSPROPS_UNMODELLED_LEVELS.  Measured (session 23, a scratch
#: copy of integrate_rays that kept its final leaves, not a command of the project) on
#: the uniform leaves of filleted_bracket, vase, tiny_part and cylinder at 1e-6, their
#: children's sums as the truth: summed over the leaves that stay lazy, the actual error
#: of the own rule is 100-200x below this charge; bench/massprops.py and bench/sweep.py
#: check the estimates against OCCT.
MASSPROPS_LAZY_ERROR_FACTOR = 1.0
MASSPROPS_LAZY_LEVELS = 6

#: A solid whose fit term alone (area x fit error per face, propagated like the estimate)
#: would take more than this share of the tolerance, measured on the base cells, is
#: fitted again before anything more is cast, to aim the term at MASSPROPS_REFIT_TARGET of
#: it (massprops._refit_part; the term scales with the fit tolerance), no closer than
#: FIT_TOLERANCE_MIN_REL.  The fit tolerance that a mass tolerance asks for
#: (fit_tolerance_rel) is sized for compact parts, whose diagonal x area / volume is
#: 10-60; a thin wall's is far larger (a 2 in x 0.065 in tube 25 in long: 773), and there
#: the fit term alone was 1.3x the volume's and 5.8x the inertia's tolerance at 1e-5 and
#: 1e-6: no number of rays could meet it (session 22's sweep).  On models/ at 1e-6 the
#: largest share is the cone's inertia, 0.40: none of them is fitted again.
MASSPROPS_REFIT_SHARE = 0.5
MASSPROPS_REFIT_TARGET = 0.1

#: Each round splits the leaves with the largest estimates until the others' sum is at
#: most this share of what the budget allows (a work setting: the stopping test does not
#: depend on it).  The split leaves' children then have to fit in the rest, so a share
#: near 1 can take an extra round, while a small one spends rays on leaves that were
#: already good enough.
MASSPROPS_SPLIT_GOAL = 0.85

#: Choosing each solid's ray direction (massprops.choose_direction).  A face that holds the
#: rays' direction, or nearly, is a wall along them: its chord is a step, or a ramp too
#: narrow to resolve, and cells across it converge at first order; a surface the rays
#: graze over a large area makes them all graze it.  Measured (session 14): a 30 x 20 x
#: 10 box at 1e-4 whose four faces are 0.05, 0.2, 1 and 3 degrees off the rays cost 866k,
#: 525k, 208k and 117k rays, where a direction that no face holds costs 54k;
#: models/loft.step at 1e-5 cost 492k rays in 10.5 s along DIRECTION and 194k in 2.2 s
#: along a direction that grazes 7x less of it (the boxes were scratch files; `solidray
#: massprops models/loft.step --tolerance 1e-5 --direction X,Y,Z` gives the loft's rays
#: along any direction, the seconds were measured while other jobs ran).  So a surface point whose |n . d| is below
#: MASSPROPS_EDGE_ON_COS (5 degrees) counts as edge-on, weighted by 1 - |n . d| / that
#: (massprops.edge_on_areas, 3 x 3 Gauss points a patch: whole faces for walls, points
#: for grazing), and a solid gets another of massprops.DIRECTION_CANDIDATES when, under
#: DIRECTION, its walls exceed MASSPROPS_EDGE_ON_WALLS or its grazing
#: MASSPROPS_EDGE_ON_GRAZING of its surface: the nearest direction whose walls are under
#: that share, or the least grazing one if it grazes at most MASSPROPS_EDGE_ON_GAIN of
#: DIRECTION's.  A silhouette's band alone differs less between directions, and turning
#: away from it was no gain: a cylinder's 2.7x less grazing cost 1% fewer rays at 1e-5,
#: box_with_holes' 2.6x less 22% more; a 100 x 60 x 40 box with a 10 mm hole and 2 mm
#: chamfers on its vertical edges (which DIRECTION sees 1.6 degrees off edge-on) 26% more
#: along the least-grazing direction at 1e-4.  So walls send a solid to the nearest
#: direction without them, and grazing alone must be large (loft: 11% of its surface;
#: spheres 4.4%, cylinders 5-7%, which a look at the 96 candidates would cost 20-60 ms on
#: the 27k-patch NURBS sphere) and another direction must graze 10x less (loft 30x; a
#: cylinder's band is sin(angle to its axis) narrower across it, 2.7x from DIRECTION in
#: theory, and 4.8x as sampled on a cylinder fitted coarsely).
MASSPROPS_EDGE_ON_COS = 0.08715574274765817   # sin(5 degrees)
MASSPROPS_EDGE_ON_WALLS = 1e-3
MASSPROPS_EDGE_ON_GRAZING = 0.08
MASSPROPS_EDGE_ON_GAIN = 0.1

#: The projection rectangle is the control points' projection widened by this fraction of
#: the diagonal, so that no ray runs exactly along the box's edge.
MASSPROPS_PLANE_PAD_REL = 1e-9

#: A patch's footprint on the projection plane (the box of its control points'
#: projections, which holds the patch's) is widened by this fraction of the diagonal, for
#: the projection's rounding (a few ulps of the coordinates): it decides only whether a
#: face that a cell's rays miss may reach the cell (massprops.footprints).
MASSPROPS_FOOTPRINT_PAD_REL = 1e-9

#: Rays start this fraction of the diagonal before the solid's control-point box along the
#: direction, so every origin is outside the solid (and its box) by a clear margin.
MASSPROPS_START_REL = 1e-2

#: Chip depth when Newton polishes every crossing (refine=True): the chip only has to
#: separate crossings and give Newton its start.  A shallow chip can leave two crossings
#: of a grazing ray in one result box (a touch, or one crossing of two), or start Newton
#: too far away; such rays are recognizable (a touch, a *folded* crossing whose results'
#: normals face both ways along the ray, an unpolished crossing, an inconsistent count)
#: and are cast again at MASSPROPS_REPAIR_DEPTH (grouping.spans' ``repair_config``).
#: Measured with ``python bench/massprops.py --depths`` (every ray of a 60k-ray, 1e-6 run
#: per solid of the 16 models, cast at D = 21 and at D + the re-cast): at D = 12 no ray's
#: span sum differs by more than 1e-9 of the chord (largest 8e-10), 0-133 rays per 60k are
#: re-cast, and the cast takes 1.1-3.4x less time than at D = 21.  With the ray frame
#: turned to fit each patch, D = 8 to 14 cost within ~15% of each other (D = 8 re-casts
#: up to 2267 rays per 60k); 12 is kept.
MASSPROPS_REFINED_DEPTH = 12

#: The full chip depth for the rays MASSPROPS_REFINED_DEPTH leaves in doubt (the
#: paper's D for L = 24).
MASSPROPS_REPAIR_DEPTH = 21

#: |n . d| below this counts as this in the per-crossing t error bounds (error/|n . d|);
#: the bound is capped by the crossing's certified bracket anyway.
MASSPROPS_COS_FLOOR = 1e-12

#: Base quadtree cells (about square) over the projection plane; each casts
#: GAUSS_POINTS**2 rays, and the first round tests them all with their children.  64
#: cells with 3 x 3 rays and 4 children each put ~2900 rays on the plane, a spacing of
#: ~1/50 of the part.
MASSPROPS_BASE_CELLS = 64

#: Deepest quadtree level: cells 2**-18 of the plane (far below any tolerance we reach).
MASSPROPS_MAX_LEVEL = 18

#: Cells whose rays do not all cross the same faces the same way are split regardless of
#: their error estimate down to 2**-STRUCTURE_LEVELS of the plane's side (a coarse cell
#: can agree with its children by luck; at 1/64 of the part the quadtree's own estimate
#: is trusted), while their whole content (area x the box's chord) exceeds the volume's
#: tolerance.  Without that condition every run cast the ~22k rays this takes on a
#: cylinder, so that a tolerance of 0.1 took as long as one of 0.01 (0.09-0.12 s; an OCCT
#: mesh with trimesh gives 4e-4 in 0.014 s); with it 1e-1 casts 3.2-3.4k rays on most
#: single parts of models/ (filleted_bracket 10.5k, plate_many_holes 7.8k, with the edge
#: probes of session 13) in 0.03-0.11 s, every estimate above its error
#: (``python bench/massprops.py --tolerances 1e-1,1e-2,1e-3``); at 1e-6 the condition
#: changed no ray.
MASSPROPS_STRUCTURE_LEVELS = 6

#: ...and cells of several structure groups that no kink or fold model fits (three groups,
#: a thin group: two edges or an edge and a silhouette meeting) down to
#: 2**-UNMODELLED_LEVELS, while their whole content (area x the box's chord) could exceed
#: the volume's tolerance: they are not in the asymptotic regime
#: MASSPROPS_CHILD_ERROR_FACTOR assumes, and their parent-children difference can agree by
#: accident.  Found on bspline_block at 1e-6 (session 10, ``python bench/massprops.py
#: --leaf-errors 1e-7 bspline_block``: each leaf against the sum of a 1e-7 run's leaves in
#: it).  With 6 levels (the same command with this set to 6) two such leaves 2**-5 of the
#: plane's side carried 1.7e-7 and 1.5e-7 of the volume as error on estimates of 4e-10
#: and 2e-10 (the whole estimate, 4.0e-7, held the 3.0e-7 total only by what the other
#: leaves over-charge); with 8 the largest such leaf error is 2.5e-8 (estimate 7e-10:
#: single leaves stay unreliable; summed, these leaves' estimate is 0.9 of their errors)
#: and the total 4.8e-8.  Leaves charged for hidden structure are split down to the same
#: level (session 15: a rotated box's corner, seen only at its tip by a boundary ray, left
#: two leaves at 2^-5 of the plane holding 2.2e-7 of the volume each on charges of 2.5e-9).
#: At every level such a cell's estimate is also at least MASSPROPS_CHILD_ERROR_FACTOR x
#: the differences between each structured child's 3 x 3 rule and its corners-and-centre
#: rule (session 17: a grazed hemisphere's leaf 2.4e-7 of the volume off on 3.3e-10).
MASSPROPS_UNMODELLED_LEVELS = 8

#: Edge probes (massprops.edge_probes): plane points this fraction of the diagonal beside
#: each edge's projection, on both sides, cast once, so that a feature between the
#: quadtree's rays (a hole, a sealed void, a slot along the rays) is seen: right beside
#: one of its edges lies inside it.  Features narrower than this in projection can still
#: hide.  (Session 13, a helper's hunt: through holes of radius 0.1-0.5 mm along the rays
#: in a 100 mm cube, sealed voids, 60 random pores, 100 holes of 0.05 mm: all reported
#: converged, estimates 1.05x to 2700x below the actual error.)
MASSPROPS_PROBE_OFFSET_REL = 2.0 ** -16

#: Edge probes of a raw patch set (no trims: each patch's four boundary curves are its
#: edges): each curve's direction at its middle is taken between the parameters this far
#: (of the patch's unit parameter range) either side of it; a curve two patches share is
#: probed once, by its middle rounded to PROBE_DEDUP_REL of the diagonal (far below any
#: patch, far above the patches' own round-off); and an edge whose projection is shorter
#: than PROBE_ALONG_REL of its length runs along the rays (a point in projection: nothing
#: beside it to probe).
MASSPROPS_PROBE_TANGENT_STEP = 1e-3
MASSPROPS_PROBE_DEDUP_REL = 1e-9
MASSPROPS_PROBE_ALONG_REL = 1e-9

#: Edge probes along a loop's projection per value-ray spacing of the base grid (so
#: that a feature along a long edge, a thin void beside it, is probed in every leaf it
#: crosses down to a few levels below the base), at least PER_LOOP per loop (each a
#: segment's middle, both sides), at most MAX in all.
MASSPROPS_PROBES_PER_SPACING = 4
#: ...at tolerances up to this one; fewer, as the square root of a coarser tolerance,
#: above it (a coarse tolerance can only be failed by a larger feature).
MASSPROPS_PROBES_DENSE_TOLERANCE = 1e-4
MASSPROPS_PROBES_PER_LOOP = 4
MASSPROPS_PROBES_MAX = 200_000

#: The finest relative tolerance taken: the moments are float64 sums over up to a million
#: rays, whose rounding alone is ~1e-16 x sqrt(rays) x the largest term; below this no
#: estimate can be certified (a tolerance of 5e-324 ran and said "converged").
MASSPROPS_TOLERANCE_MIN = 1e-14

#: Ray budget per solid; past it refinement stops and the result says it did not converge
#: (its error estimate is then larger than the tolerance, and reported).  It is a ray
#: count, not a time, so that the result does not depend on the machine.  At the default
#: tolerance 1e-6 (``python bench/massprops.py``, 2-core machine): in session 9, with
#: 300,000 only the cone converged and plate_many_holes missed the volume target (2.3e-6);
#: with 1,000,000 (session 10, e028766) 11 of the 16 models converge (0.21-0.98M rays,
#: 0.6-3.3 s), every model meets the accuracy targets, and the five that stop at the
#: budget take 2.6-4.8 s (loft 11.2 s: its rays near the silhouettes graze large
#: B-spline patches).
MASSPROPS_MAX_RAYS = 1_000_000

#: A solid whose rays stay inconsistent (after the deeper re-cast and the nudged ones:
#: grouping.spans' repair) more often than MASSPROPS_INCONSISTENT_MIN rays and this share
#: of the rays cast gets a warning; where they also cover MASSPROPS_INCONSISTENT_AREA of
#: the plane it does not bound a volume: mass_properties raises
#: massprops.InconsistentSolidError instead of refining towards the inconsistent rays
#: (each is charged its whole chord, so the quadrature chases them to the ray budget).
#: Valid solids leave 0-3 of up to 1M rays inconsistent (session 11: the 16 models at
#: 1e-6, ``python bench/massprops.py``; the 27 valid solids of ``python bench/sweep.py``
#: at 1e-4 and 1e-6, the 'inc' column; the four files of shared/step at 1e-4 and 1e-6;
#: 20 more cadquery parts of a scratch hunt at 1e-4), a share of at most 3e-6.
#: Measured on bad ones (session 11): a
#: self-intersecting cadquery sweep (a circle swept along a 3-D spline with isFrenet:
#: OCCT's BRepCheck passes it), before this check, left 772k of 1.02M rays inconsistent
#: (34 s, volume 2.2e-2 off); a unit cube of patches missing one face 950k of 1.04M; one
#: with a face turned inside out 948k of 1.04M.
MASSPROPS_INCONSISTENT_MIN = 100
MASSPROPS_INCONSISTENT_SHARE = 1e-3

#: ...but refused only where those rays also stand for more than this share of the
#: projection plane (their quadrature weights, summed over every cell evaluated): a
#: missing or inverted face, or a self-crossing surface, spoils an area, while rays that
#: slip through gaps at edges (a CAD model sewn at 1e-2 mm, a coarse fit) lie in bands
#: that shrink with the cells around them, are charged their chord and warned about
#: (above MASSPROPS_INCONSISTENT_SHARE), not refused.  A refusal states the share: at
#: 1e-4, the open cube of test_not_a_solid_is_refused 0.30 (after 3169 rays), the
#: inverted one 0.48 (657), ``solidray massprops models/bad/self_intersecting.step
#: --tolerance 1e-4`` 0.19 (657).  Measured in session 12 at 1e-4 with the refusal off
#: (a scratch run, budget 300k rays; the hunt files are not in the repository): the open
#: cube 0.90 of the plane, the inverted one 2.45, the
#: self-crossing sweep (models/bad) 0.95, each from the first 657 rays; valid solids whose
#: faces leave gaps: a box with its top lifted 3e-3 mm and sewn 9e-5, a cylinder with a
#: 2.5e-3 mm gap round both rims 4.4e-3, a chamfered 48-gon prism whose edges miss by
#: 5e-3 mm 2.5e-3, the cylinder fitted to 1e-4 of its size 2.1e-3 (all four refused by
#: the count alone before).
MASSPROPS_INCONSISTENT_AREA = 0.05

#: Floor of the volume scale as a fraction of the box volume (a solid the coarse rays
#: miss entirely must not get a zero scale).
MASSPROPS_MIN_VOLUME_REL = 1e-12

#: Rays per call of the span finder: bounds the memory of the chip's result lists (a ray
#: grazing a silhouette at depth 21 returns thousands of results).
MASSPROPS_CAST_BLOCK = 8192

#: Gauss-Legendre points per direction when integrating a cell's kink or fold model (no
#: rays: the model is a formula).  8 points integrate the kink model's polynomial pieces
#: exactly and a fold's on a line, after the square-root substitutions, to ~1e-12
#: relative; a model on a conic (massprops._conic_integral, per segment of its graded
#: cut) to 1e-13 .. 1e-9 of the cell's largest moment
#: (``test_conic_integral_against_its_subdivision_and_brute_force``).
MASSPROPS_MODEL_GAUSS = 8

#: A cell's kink/fold model is refused (the cell is left to subdivision) when the rays a
#: plane is fitted to are too thinly spread: the determinant of their normal matrix in
#: cell coordinates [-1, 1]^2, per ray cubed, below this.  Rays evenly over the cell give
#: ~0.1; rays on one row or column give 0.
MASSPROPS_MODEL_DET_MIN = 1e-4

#: A kink or fold model's quadratic or cubic fit (massprops._fit_poly: a kink's T0, T1, T2,
#: a fold's squared pair length and means) of one side's rays falls back to one degree
#: less, then to the plane, when the rays do not pin it down: a Cholesky pivot of
#: its normal matrix, scaled to a unit diagonal, below this.  On a cell's 45 rays (its own
#: 3 x 3 Gauss points and its children's): all of them 0.44 (quadratic) and 0.099
#: (cubic); the half x > 0, 21 rays, 0.018 and 2.6e-4; the third x > 0.3, 15 rays,
#: 4.3e-4 (quadratic; the cubic is singular: 3 columns); a corner x + y > 0.8, 7 rays,
#: too few for either.  The rays are exact to Newton's residual, so a pivot of 1e-4
#: (coefficients at most ~100x the data's noise) costs nothing; at 1e-3 a half-cell's T2
#: got only a quadratic: ``python bench/massprops.py shelled_box`` (session 15, before the
#: conic models, which do not change this model's rays) cast 174,582 rays with this at
#: 1e-4 and 221,084 with it set to 1e-3 (est/err 6.2 and 5.5).
MASSPROPS_MODEL_PIVOT_MIN = 1e-4

#: Crossings per ray kept for the kink/fold models' face comparison (a work limit, not a
#: tolerance): a cell with a ray that crosses more faces is left to subdivision.
MASSPROPS_MODEL_MAX_CROSSINGS = 16



#: STEP text checks (cad_import): a CARTESIAN_TRANSFORMATION_OPERATOR's scale counts as
#: 1 within this relative difference (a scale written as 1.0000000001 by a float printer
#: is a rigid placement; anything further from 1 is refused, OCCT ignores it), and a
#: conversion-based length unit's factor is its name's (25.4 for an INCH) within this
#: one (files write 25.4, 25.39999999 or 0.0254 m), else it is labelled by its factor.
STEP_SCALE_ONE_REL = 1e-9
STEP_UNIT_FACTOR_REL = 1e-6
