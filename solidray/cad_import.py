"""STEP import: solids, faces, trim loops and bicubic Bezier patches, in millimetres.

This is the one module of solidray that imports OCP (OCCT's Python binding).  Everything
it returns is plain numpy data: a :class:`Model` holds its solids (names and assembly paths
from the STEP products), its faces (surface type, orientation, (u, v) bounds, trim loops,
measured fit error) and one :class:`~solidray.patchset.PatchSet` of bicubic Bezier patches
that covers every face over its (u, v) bounds.  The trim loops decide which hits on those
patches count (:meth:`Model.face_contains`).

Conversion of a face (``face_patches``):

* **planes** become one flat bicubic patch over the face's (u, v) bounds; **polynomial
  B-splines / Beziers of degree <= 3** are split into Bezier patches (OCCT's
  ``GeomConvert_BSplineSurfaceToBezierSurface``) and degree-elevated to bicubic
  (``Geom_BezierSurface.Increase``).  Both are exact up to rounding.
* **everything else** (cylinders, cones, spheres, tori, rational splines, revolutions,
  extrusions, offsets, any other surface OCCT can evaluate) is fitted by bicubic Hermite
  patches on a tensor grid over the face's (u, v) bounds: corner points, first
  derivatives scaled by the cell sizes and the twist ``S_uv``, taken from OCCT's ``D2``.
  The grid starts at the surface's knots (if any) and each knot interval is subdivided
  uniformly, per direction, until the error measured against OCCT's own evaluation is
  below the tolerance.  A tensor grid makes neighbouring patches of a face share their
  edge curves bit for bit (no T-junctions); seams and degenerate edges (poles, apexes)
  are snapped so that they close exactly.

The achieved error of every face is *measured* (distance between patch point and OCCT's
surface point at the same (u, v), on a 5 x 5 grid per patch), stored in
``Face.fit_error`` and never assumed, also for the exact cases.

Units: OCCT's reader converts the file's length unit to millimetres; the file's own unit
is read from the STEP header entities and reported as ``Model.file_unit``: where the file
has several representation contexts, the unit of those that hold its solids (an
assembly's context can be in another).
"""
from __future__ import annotations

import collections
import contextlib
import math
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from . import tolerances
from .bezier import grid_points as bezier_eval
from .patchset import PatchSet
from .tolerances import length_scale

from OCP.BRep import BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Curve, BRepAdaptor_Curve2d, BRepAdaptor_Surface
from OCP.Extrema import Extrema_ExtPC
from OCP.BRepBndLib import BRepBndLib
from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeSolid
from OCP.BRepClass3d import BRepClass3d_SolidClassifier
from OCP.BRepLib import BRepLib
from OCP.BRepTools import BRepTools, BRepTools_WireExplorer
from OCP.Bnd import Bnd_Box
from OCP.GeomAbs import (GeomAbs_BezierSurface, GeomAbs_BSplineSurface, GeomAbs_Cone,
                         GeomAbs_Cylinder, GeomAbs_Line, GeomAbs_OffsetSurface,
                         GeomAbs_OtherSurface, GeomAbs_Plane, GeomAbs_Sphere,
                         GeomAbs_SurfaceOfExtrusion, GeomAbs_SurfaceOfRevolution,
                         GeomAbs_Torus, GeomAbs_BSplineCurve)
from OCP.GeomConvert import GeomConvert, GeomConvert_BSplineSurfaceToBezierSurface
from OCP.IFSelect import IFSelect_RetDone
from OCP.Interface import Interface_Static
from OCP.Precision import Precision
from OCP.ShapeAnalysis import ShapeAnalysis
from OCP.STEPCAFControl import STEPCAFControl_Controller, STEPCAFControl_Reader
from OCP.TColGeom import TColGeom_Array2OfBezierSurface
from OCP.TColStd import TColStd_Array1OfReal, TColStd_SequenceOfAsciiString
from OCP.TCollection import TCollection_ExtendedString
from OCP.TDataStd import TDataStd_Name
from OCP.TDF import TDF_Label, TDF_LabelSequence
from OCP.TDocStd import TDocStd_Document
from OCP.TopAbs import (TopAbs_FACE, TopAbs_IN, TopAbs_FORWARD, TopAbs_REVERSED,
                        TopAbs_EDGE, TopAbs_SHELL, TopAbs_SOLID, TopAbs_WIRE)
from OCP.TopExp import TopExp, TopExp_Explorer
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS
from OCP.UnitsMethods import UnitsMethods_LengthUnit_Millimeter
from OCP.XCAFDoc import XCAFDoc_DocumentTool, XCAFDoc_ShapeTool
from OCP.gp import gp_Pnt, gp_Vec

__all__ = ["CadImportError", "Solid", "Face", "Model", "load_step", "face_patches",
           "hermite_patches", "bezier_eval", "contains_kernel"]

#: Work limits (not tolerances): a face that needs more patches or rounds than this is
#: kept at the best fit reached and reported with a warning (its fit_error says how good).
MAX_PATCHES_PER_FACE = 1 << 16
MAX_FIT_ROUNDS = 12
#: Most chords per pcurve of a trim loop.
MAX_TRIM_SEGMENTS = 1 << 20
#: The trim kernel sorts each face's loop segments into horizontal (constant-v) bins,
#: about this many segments per bin, at most MAX_TRIM_BINS bins per face.
TRIM_SEGMENTS_PER_BIN = 2
MAX_TRIM_BINS = 1 << 15
#: Work shape, not a tolerance: a face's patches are split (exactly, by de Casteljau) along
#: a direction whose control curves bow away from their chords by more than this fraction
#: of the patch's shorter side, into ``ceil(sqrt(sag / (fraction x side)))`` pieces (the
#: sag falls as 1/k^2), so that the chip's boxes and the culling's hulls hug the surface.
#: A long, bowed patch (a revolved profile fitted as 4-degree strips along it) has boxes
#: and projected hulls much wider than the surface.  Measured with ``python
#: bench/massprops.py --flatten-ab 3`` (tolerance 1e-6, splitting off / on, in turns):
#: vase 386 -> 2050 patches, 3.45 -> 1.69 s (2.04x), repaired rays 202 -> 21; loft 9 -> 20
#: patches, 3.05 -> 2.50 s (1.22x), 1736 -> 738; the torus and cylinder have no such
#: patches (sag/side <= 0.04): the same patches and rays.
FLATTEN_SAG_FRACTION = 0.25
#: Most pieces one patch row or column is split into by the above.
MAX_FLATTEN_SPLITS = 64
#: A patch whose shorter side is under this fraction of the face's median shorter side
#: (a sliver next to a knot) does not make its row or column split.
FLATTEN_SLIVER_FRACTION = 0.25
#: Work shape, not a tolerance: the row or column of patches next to a collapsed edge of
#: a face's grid where the surface has no tangent plane (a cone's apex: the edge's unit
#: tangents leave the point in more than a plane, by over APEX_SPREAD, the smallest over
#: the largest singular value of their stack) is split, exactly, at 1 - 2**-k of its way
#: toward the edge for k = 1 .. DEGENERATE_EDGE_LEVELS, so that the patches holding the
#: point are 2**-DEGENERATE_EDGE_LEVELS of the row's width.  (A sphere's pole, smooth, is
#: left: its rays were right, and its 162 columns would add 3240 patches to models/
#: sphere.step, 3% of the NURBS sphere's time at 1e-6.)  A ray through or near the
#: point meets the 2**D subpatches that hold it in each of them, overflows
#: KernelConfig.max_results and is searched shallower, in boxes of the patch's size times
#: 2**-(D - 4 n): measured before (session 14, a helper's hunt), a 10 mm cone's axis ray
#: left it 9e-3 mm short of its apex, and rays 1.2e-3 of its height below the apex lost
#: their span (both crossings in one box).
DEGENERATE_EDGE_LEVELS = 10
APEX_SPREAD = 1e-3
#: Per-patch sample grid (s and t) of the fit's own error measurement; the corners are
#: interpolated exactly, the 1/2 points sit on the peak of the Hermite error.
FIT_SAMPLES = np.array([0.0, 0.25, 0.5, 0.75, 1.0])

SURFACE_TYPES = {
    GeomAbs_Plane: "plane", GeomAbs_Cylinder: "cylinder", GeomAbs_Cone: "cone",
    GeomAbs_Sphere: "sphere", GeomAbs_Torus: "torus", GeomAbs_BSplineSurface: "bspline",
    GeomAbs_BezierSurface: "bezier", GeomAbs_SurfaceOfRevolution: "revolution",
    GeomAbs_SurfaceOfExtrusion: "extrusion", GeomAbs_OffsetSurface: "offset",
    GeomAbs_OtherSurface: "other",
}


class CadImportError(ValueError):
    """A STEP file that cannot be turned into solids; the message is one line naming the
    file and the problem."""


# --------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------

@dataclass
class Solid:
    """One solid of a model.

    Attributes
    ----------
    index : int
    name : str
        The solid's own name where the file gives one (its MANIFOLD_SOLID_BREP's, e.g.
        'Body1' of several bodies in one part), else from the STEP instance (its
        NEXT_ASSEMBLY_USAGE_OCCURRENCE name, unless that is empty, a bare number or an
        OCCT label entry '=>[0:1:1:1]') or else its product.
    path : str
        Assembly path of those names, e.g. ``"TOP/BOTTOM/box1"``; a part holding several
        solids appends ``[k]``; repeated paths (instances without names of their own)
        append ``#n``.
    note : str
        ``''`` or what was done to make it a solid (e.g. ``'closed shell treated as a
        solid'``, ``'inside-out solid: orientation reversed'``).
    face_indices : (f,) int
        Indices into ``Model.faces``.
    tolerance : float
        Absolute fit tolerance (mm) of this solid's faces: the relative tolerance times
        ``length_scale``, or the absolute one the import was given.
    length_scale : float
        The solid's own bounding-box diagonal (mm).
    """

    index: int
    name: str
    path: str
    note: str
    face_indices: np.ndarray
    tolerance: float = 0.0
    length_scale: float = 1.0


@dataclass
class Face:
    """One trimmed face.

    Attributes
    ----------
    index : int
    solid : int
    surface_type : str
        'plane', 'cylinder', 'cone', 'sphere', 'torus', 'bspline', 'bezier',
        'revolution', 'extrusion', 'offset' or 'other'.
    reversed : bool
        The face is REVERSED in its solid: the outward normal is ``-(S_u x S_v)``.
    uv_bounds : (4,) float
        ``(umin, umax, vmin, vmax)``: the patches of the face cover exactly this box.
    loops : list of (n, 2) float
        Boundary loops in face (u, v), outer loop first (by OCCT's ``OuterWire``), each
        explicitly closed: ``loop[0] == loop[-1]``.  Inside is decided by the even-odd rule
        over all loops, so the loops' directions do not matter.
    fit_error : float
        Largest measured distance (mm) between a patch point and OCCT's surface point at
        the same (u, v).
    exact : bool
        The surface is represented exactly (plane, polynomial spline of degree <= 3).
    patch_slice : slice
        The face's patches in ``Model.patches``, a ``grid[0] x grid[1]`` tensor grid stored
        u-major (patch ``(i, j)`` at ``start + i * grid[1] + j``).
    grid : (int, int)
        Patches in u and in v.
    uv_scale : (2,) float
        Upper bounds of ``|dS/du|`` and ``|dS/dv|`` over the face (mm per parameter
        unit), from the patches' control nets; they map the trim band to (u, v).
    edge_gap : float
        Largest measured distance (mm) between a boundary edge's 3D curve and this face's
        surface along the edge's pcurve (:func:`edge_gap`): how far the CAD model's own
        faces miss their shared edges, which its edge tolerances allow and no fit can
        remove.
    loop_gap : float
        Largest gap (mm) between consecutive edges of its boundary loops (the end of one
        edge's pcurve and the start of the next, on the surface): a vertex the file puts
        off its edges' lines (a Siemens NX prism, 4.4e-6 mm) leaves the face's boundary,
        and so the solid next to it, defined only to that.
    """

    index: int
    solid: int
    surface_type: str
    reversed: bool
    uv_bounds: np.ndarray
    loops: list
    fit_error: float
    exact: bool
    patch_slice: slice
    grid: tuple = (1, 1)
    uv_scale: np.ndarray = field(default_factory=lambda: np.ones(2))
    edge_gap: float = 0.0
    loop_gap: float = 0.0


@dataclass
class Model:
    """Solids, faces and bicubic patches of one STEP file, in millimetres.

    Attributes
    ----------
    path : str
    file_unit : str
        The length unit the file declares for its solids ('millimetre', 'inch', 'metre',
        ...; several, comma-separated, where its solids' contexts differ).
    unit : str
        Always 'mm': lengths of the model after OCCT's conversion.
    tolerance : float
        Absolute fit tolerance (mm): the largest of the solids' (``Solid.tolerance``; a
        relative tolerance scales with each solid's own size, so a small part of a large
        assembly is fitted as closely, relative to itself, as the large one).
    solids, faces : list
    patches : PatchSet
    warnings : list of str
        What was skipped or repaired (free faces, open shells, faces that missed the
        tolerance ...).
    seconds : float
        Wall time of the import.
    length_scale : float
        Bounding-box diagonal (mm) of all solids.
    relative_tolerance : float or None
        The relative fit tolerance each solid was fitted to (of its own diagonal), or None
        where the import was given an absolute tolerance.
    """

    path: str
    file_unit: str
    unit: str
    tolerance: float
    solids: list
    faces: list
    patches: PatchSet
    warnings: list
    seconds: float
    length_scale: float = 1.0
    relative_tolerance: float | None = None
    _occt_faces: list = field(default=None, repr=False, compare=False)
    _occt_solids: list = field(default=None, repr=False, compare=False)
    _trim: tuple = field(default=None, repr=False, compare=False)
    _band: tuple = field(default=None, repr=False, compare=False)
    #: The ``solid`` the model was loaded with (None: every closed solid), and the names
    #: of every closed solid of the file, loaded or not.
    selection: object = None
    all_solid_names: list = None

    def __getstate__(self):
        # OCCT handles do not pickle: ship the numpy data only
        state = dict(self.__dict__)
        state["_occt_faces"] = None
        state["_occt_solids"] = None
        state["_trim"] = None
        return state

    # -- trimming --------------------------------------------------------------------
    def trim_arrays(self):
        """Flat arrays of all loops, as the trim kernel wants them (built once)."""
        if self._trim is None:
            self._trim = trim_arrays(self.faces)
        return self._trim

    def face_contains(self, face_ids, u, v, band=None):
        """Whether face points (u, v) lie on the trimmed faces (boundary counts as inside).

        Parameters
        ----------
        face_ids : (n,) int
            Face index per query (``Model.faces``); negative (an untrimmed patch) is
            always inside.
        u, v : (n,) float
            Face parameters, e.g. ``param_map`` applied to a hit's patch (s, t).
        band : float, optional
            Boundary band in mm (default ``TRIM_BAND_FACTOR`` times the fit tolerance of
            each face's solid): points closer than this to a loop (through the face's
            ``uv_scale``) count as inside.

        Returns
        -------
        (n,) bool
        """
        face_ids = np.ascontiguousarray(face_ids, dtype=np.int64).reshape(-1)
        u = np.ascontiguousarray(u, dtype=np.float64).reshape(-1)
        v = np.ascontiguousarray(v, dtype=np.float64).reshape(-1)
        if not (face_ids.shape == u.shape == v.shape):
            raise ValueError("face_ids, u and v must have the same length")
        seg, face_bins, face_bin_ptr, bin_ptr, bin_seg, uv_scale = self.trim_arrays()
        if band is None:
            band = tolerances.TRIM_BAND_FACTOR * self._face_tolerances()
        band = np.broadcast_to(np.asarray(band, float).reshape(-1, 1), uv_scale.shape)
        band_uv = np.zeros_like(uv_scale)
        ok = uv_scale > 0.0
        band_uv[ok] = band[ok] / uv_scale[ok]
        out = np.empty(face_ids.shape[0], dtype=np.bool_)
        contains_kernel(face_ids, u, v, seg, face_bins, face_bin_ptr, bin_ptr, bin_seg,
                        band_uv, out)
        return out

    def _face_tolerances(self):
        """(F,) float: per face, its solid's :meth:`edge_bands` (mm)."""
        return self._bands()[1]

    def edge_bands(self):
        """(S,) float: per solid, how far apart its faces may be at their edges (mm): its
        fit tolerance, or the CAD model's own largest edge gap (``Face.edge_gap``) where
        that is larger.  Trims and grouping widen each face's edges by it, so that a ray
        through an edge meets both faces (and grouping merges the two) rather than
        slipping between them."""
        return self._bands()[0]

    def _bands(self):
        """(per solid (S,), per face (F,)) edge bands, computed once: every cast's trim
        test and grouping ask for them."""
        if self._band is None:
            band = np.array([s.tolerance for s in self.solids], float)
            solid = np.array([f.solid for f in self.faces], np.int64)
            if solid.size:
                np.maximum.at(band, solid, np.array([f.edge_gap for f in self.faces]))
            self._band = (band, band[solid] if solid.size else np.zeros(0))
        return self._band

    @property
    def edge_band(self) -> float:
        """The largest of :meth:`edge_bands` (what grouping widens every edge by)."""
        return float(self.edge_bands().max()) if self.solids else float(self.tolerance)

    # -- helpers -----------------------------------------------------------------------
    def patch_uv(self, patch_ids, s, t):
        """Face (u, v) of patch points (s, t) via ``param_map``: ((n,) float, (n,) float)."""
        pm = self.patches.param_map[np.asarray(patch_ids)]
        s = np.asarray(s, float)
        t = np.asarray(t, float)
        return pm[:, 0] + s * (pm[:, 1] - pm[:, 0]), pm[:, 2] + t * (pm[:, 3] - pm[:, 2])

    def surface_points(self, face_index, u, v):
        """OCCT's own evaluation of face ``face_index`` at (u, v): (n, 3) float (mm).

        Only available on the model returned by :func:`load_step` (not after pickling).
        """
        if self._occt_faces is None:
            raise RuntimeError("the OCCT faces are not kept on this model (pickled copy?)")
        ad = BRepAdaptor_Surface(self._occt_faces[face_index])
        return eval_points(ad, np.asarray(u, float), np.asarray(v, float))

    def occt_face(self, face_index):
        """The OCCT face (TopoDS_Face, location applied) behind ``faces[face_index]``."""
        if self._occt_faces is None:
            raise RuntimeError("the OCCT faces are not kept on this model (pickled copy?)")
        return self._occt_faces[face_index]

    def occt_solid(self, index):
        """The OCCT solid (TopoDS_Solid, location applied) behind ``solids[index]``."""
        if self._occt_solids is None:
            raise RuntimeError("the OCCT solids are not kept on this model (pickled copy?)")
        return self._occt_solids[index]

    def refit(self, index: int, relative_tolerance: float) -> "Model":
        """Solid ``index`` fitted again, to ``relative_tolerance`` of its own diagonal, from
        the OCCT solid kept at import (the file is not read again), as a one-solid model
        (this one is not changed)."""
        shape = self.occt_solid(index)
        rel = float(relative_tolerance)
        if not (rel > 0.0 and math.isfinite(rel)):
            raise CadImportError(f"{self.path}: fit tolerance must be positive, got {rel}")
        sol = self.solids[index]
        it = _SolidItem(sol.name, sol.path, shape, sol.note, _bbox_corners([shape]))
        return _fit_solids(self.path, [it], None, rel, [], time.perf_counter(),
                           self.file_unit, self.length_scale, self.all_solid_names,
                           sol.path or sol.name)

    def solid_model(self, index: int) -> "Model":
        """A model holding only solid ``index`` (re-indexed from 0), with that solid's fit
        tolerance and length scale."""
        sol = self.solids[index]
        faces, sets, occt = [], [], []
        start = 0
        for new_i, fi in enumerate(sol.face_indices):
            f = self.faces[int(fi)]
            p = self.patches.subset(np.arange(f.patch_slice.start, f.patch_slice.stop))
            n = len(p)
            sets.append(PatchSet(p.control_points, np.zeros(n, np.int64),
                                 np.full(n, new_i, np.int64), p.sign, p.param_map))
            faces.append(Face(new_i, 0, f.surface_type, f.reversed, f.uv_bounds, f.loops,
                              f.fit_error, f.exact, slice(start, start + n), f.grid,
                              f.uv_scale, f.edge_gap, f.loop_gap))
            if self._occt_faces is not None:
                occt.append(self._occt_faces[int(fi)])
            start += n
        solid = Solid(0, sol.name, sol.path, sol.note, np.arange(len(faces)), sol.tolerance,
                      sol.length_scale)
        return Model(self.path, self.file_unit, self.unit, sol.tolerance, [solid], faces,
                     PatchSet.concatenate(sets), list(self.warnings), self.seconds,
                     sol.length_scale, self.relative_tolerance,
                     occt if self._occt_faces is not None else None,
                     None if self._occt_solids is None else [self._occt_solids[index]])

    @property
    def fit_error(self) -> float:
        """Largest measured fit error over all faces (mm)."""
        return max((f.fit_error for f in self.faces), default=0.0)

    def _tolerance_text(self) -> str:
        if self.relative_tolerance is None or len(self.solids) == 1:
            return f"{self.tolerance:.3g} mm"
        return (f"{self.relative_tolerance:.3g} of each solid's diagonal "
                f"(largest {self.tolerance:.3g} mm)")

    def describe(self) -> str:
        """A few lines for people: units, solids, faces, patches, fit error, warnings."""
        lines = [f"{self.path}: lengths in {self.unit} (file unit: {self.file_unit}, "
                 f"converted by OCCT's reader)",
                 f"  {len(self.solids)} solid(s), {len(self.faces)} faces, "
                 f"{len(self.patches)} patches; fit tolerance {self._tolerance_text()}, "
                 f"largest measured fit error {self.fit_error:.3g} mm; {self.seconds:.2f} s"]
        for s in self.solids:
            note = f"  ({s.note})" if s.note else ""
            lines.append(f"  solid {s.index}: {s.name!r} at {s.path!r}, "
                         f"{len(s.face_indices)} faces{note}")
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Bezier / Hermite maths (numpy, no OCCT)
# --------------------------------------------------------------------------------------

def hermite_patches(S, Su, Sv, Suv, ug, vg):
    """Bicubic Hermite patches of a tensor grid of surface samples, as Bezier nets.

    Corner ``c`` of cell (i, j) with cell sizes ``du, dv`` and inward signs ``a, b``
    (+1 at the low corner, -1 at the high one) gives the four control points nearest it:
    ``S``, ``S + a S_u du/3``, ``S + b S_v dv/3`` and
    ``S + a S_u du/3 + b S_v dv/3 + a b S_uv du dv/9``.  The edge curve between two cells
    depends only on the data at its two end nodes and on the shared cell size, so
    neighbours share it exactly.

    Parameters
    ----------
    S, Su, Sv, Suv : (m, n, 3) float
        Point, first derivatives and twist at the grid nodes.
    ug : (m,) float
    vg : (n,) float

    Returns
    -------
    (m-1, n-1, 4, 4, 3) float
    """
    nu, nv = len(ug) - 1, len(vg) - 1
    du = np.diff(ug)[:, None, None]
    dv = np.diff(vg)[None, :, None]
    cp = np.empty((nu, nv, 4, 4, 3))
    for ci in (0, 1):
        for cj in (0, 1):
            a, b = 1 - 2 * ci, 1 - 2 * cj
            i0, j0 = 3 * ci, 3 * cj
            sl = (slice(ci, ci + nu), slice(cj, cj + nv))
            p, pu, pv, puv = S[sl], Su[sl] * (a * du / 3.0), Sv[sl] * (b * dv / 3.0), \
                Suv[sl] * (a * b * du * dv / 9.0)
            cp[:, :, i0, j0] = p
            cp[:, :, i0 + a, j0] = p + pu
            cp[:, :, i0, j0 + b] = p + pv
            cp[:, :, i0 + a, j0 + b] = p + pu + pv + puv
    return cp


def snap_patch_grid(cp, snap):
    """Close seams and collapse degenerate edges of a face's patch grid, in place.

    The two sides of a closed direction (a full cylinder's u = 0 and u = 2 pi) and all
    control points of an edge of the whole grid that is one point in 3D (a sphere's poles,
    a cone's apex) come out of OCCT equal only up to rounding.  Where they agree within
    ``snap`` they are made bitwise equal, so that no ray can slip through.

    Parameters
    ----------
    cp : (nu, nv, 4, 4, 3) float
    snap : float
        Largest distance (mm) that is closed.
    """
    # seam in u: the s = 1 edges of the last column are the s = 0 edges of the first
    if np.max(np.abs(cp[-1, :, 3] - cp[0, :, 0])) <= snap:
        cp[-1, :, 3] = cp[0, :, 0]
    if np.max(np.abs(cp[:, -1, :, 3] - cp[:, 0, :, 0])) <= snap:
        cp[:, -1, :, 3] = cp[:, 0, :, 0]
    # degenerate edges of the whole grid: every control point of the edge one point
    for edge in (cp[:, 0, :, 0], cp[:, -1, :, 3], cp[0, :, 0, :], cp[-1, :, 3, :]):
        pts = edge.reshape(-1, 3)
        if np.max(np.abs(pts - pts[0])) <= snap:
            edge[...] = pts[0]
    return cp


def _curve_sag(cp, axis):
    """(nu, nv) float: per patch of a grid ``cp (nu, nv, 4, 4, 3)``, the largest distance
    of an inner control point of a control curve along ``axis`` (2: s, 3: t) from the
    line through the curve's end points (from the first end point if they coincide)."""
    c = np.moveaxis(cp, axis, 2)                    # (nu, nv, 4 along the curve, 4, 3)
    a, b = c[:, :, 0], c[:, :, 3]
    ch = b - a
    ln = np.linalg.norm(ch, axis=-1, keepdims=True)
    u = np.divide(ch, ln, out=np.zeros_like(ch), where=ln > 0.0)
    worst = np.zeros(cp.shape[:2])
    for k in (1, 2):
        r = c[:, :, k] - a
        off = r - (r * u).sum(axis=-1, keepdims=True) * u
        worst = np.maximum(worst, np.linalg.norm(off, axis=-1).max(axis=2))
    return worst


def _split_pieces(c, k, ts=None):
    """The k pieces of Bezier nets ``c (4, ...)`` (the curve index first) at s = m / k (or
    at the breaks ``ts``, from 0 to 1), by blossoming: piece [a, b] has control points
    ``B(a^(3 - j) b^j)``.  A piece's end (b, b, b) and the next one's start are the same
    operations on the same float, so they are bitwise equal; at s = 0 and 1 the net's own
    end points come out exactly (a -0.0 may come out +0.0: equal in value, the same to the
    chip)."""
    if ts is None:
        ts = np.linspace(0.0, 1.0, k + 1)
    out = []
    for a, b in zip(ts[:-1], ts[1:]):
        q = np.empty_like(c)
        for j in range(4):
            pts = c
            for t in [a] * (3 - j) + [b] * j:
                pts = (1.0 - t) * pts[:-1] + t * pts[1:]
            q[j] = pts[0]
        out.append(q)
    return out


def refine_degenerate_edges(cp, ug, vg, levels=DEGENERATE_EDGE_LEVELS):
    """Split the row or column next to each collapsed edge of a face's patch grid that is an
    apex geometrically toward it (:data:`DEGENERATE_EDGE_LEVELS`); returns ``(cp, ug,
    vg)``, unchanged where no edge of the whole grid is one point, or it is a smooth pole,
    or the split would pass :data:`MAX_PATCHES_PER_FACE`.

    Parameters
    ----------
    cp : (nu, nv, 4, 4, 3) float
    ug, vg : (nu + 1,), (nv + 1,) float
    """
    def one_point(edge):
        pts = edge.reshape(-1, 3)
        return bool(np.all(pts == pts[0]))

    def apex(edge, nxt):
        # a collapsed edge whose unit tangents (to the next control points) span 3D
        v = (nxt - edge).reshape(-1, 3)
        ln = np.linalg.norm(v, axis=1)
        v = v[ln > 0.0] / ln[ln > 0.0, None]
        if v.shape[0] < 3:
            return False
        sv = np.linalg.svd(v, compute_uv=False)
        return bool(sv[2] > APEX_SPREAD * sv[0])

    toward_one = np.concatenate([[0.0], 1.0 - 0.5 ** np.arange(1, levels + 1), [1.0]])
    toward_zero = (1.0 - toward_one)[::-1]
    for axis in (1, 0):   # rows (t, v) first, then columns (s, u)
        n = cp.shape[axis]
        first = cp[:, 0, :, 0] if axis == 1 else cp[0, :, 0, :]
        first_next = cp[:, 0, :, 1] if axis == 1 else cp[0, :, 1, :]
        last = cp[:, -1, :, 3] if axis == 1 else cp[-1, :, 3, :]
        last_next = cp[:, -1, :, 2] if axis == 1 else cp[-1, :, 2, :]
        which = [(n - 1, toward_one)] if one_point(last) and apex(last, last_next) else []
        if one_point(first) and apex(first, first_next):
            which.append((0, toward_zero))   # (the last first: its index stays valid)
        for j, ts in which:
            n_new = cp.shape[1 - axis] * (cp.shape[axis] + levels)
            if n_new > MAX_PATCHES_PER_FACE:
                continue
            g = vg if axis == 1 else ug
            # the row (column) j as nets with the split curve index first
            if axis == 1:
                net = np.moveaxis(cp[:, j], 2, 0)          # (4 t, nu, 4 s, 3)
                pieces = [np.moveaxis(q, 0, 2) for q in _split_pieces(net, 0, ts)]
                cp = np.concatenate([cp[:, :j], np.stack(pieces, axis=1), cp[:, j + 1:]],
                                    axis=1)
            else:
                net = np.moveaxis(cp[j], 1, 0)             # (4 s, nv, 4 t, 3)
                pieces = [np.moveaxis(q, 0, 1) for q in _split_pieces(net, 0, ts)]
                cp = np.concatenate([cp[:j], np.stack(pieces), cp[j + 1:]])
            nodes = g[j] + ts * (g[j + 1] - g[j])
            nodes[-1] = g[j + 1]
            g = np.concatenate([g[:j], nodes[:-1], g[j + 1:]])
            if axis == 1:
                vg = g
            else:
                ug = g
    return np.ascontiguousarray(cp), ug, vg


def flatten_grid(cp, ug, vg, rounds=4):
    """Split a face's patch grid where its patches bow (:data:`FLATTEN_SAG_FRACTION`).

    Whole columns (u-cells) and rows (v-cells) are split, each into the most pieces one
    of its patches asks for (slivers, under :data:`FLATTEN_SLIVER_FRACTION` of the face's
    median short side, do not ask), so the grid stays a tensor grid whose patches meet
    edge to edge (bitwise, but for the sign of a zero); the outer edges are kept.
    Splitting one way shortens the sides the other way's sag is measured against, so this
    repeats (at most ``rounds`` times) until no patch bows.  Returns ``(cp, ug, vg)``, unchanged where nothing bows;
    a split that would pass :data:`MAX_PATCHES_PER_FACE` is not made.

    Parameters
    ----------
    cp : (nu, nv, 4, 4, 3) float
    ug, vg : (nu + 1,), (nv + 1,) float
        The grid's nodes in the face's (u, v).
    """
    for _ in range(rounds):
        side_s = np.linalg.norm(np.diff(cp, axis=2), axis=-1).sum(axis=2).max(axis=2)
        side_t = np.linalg.norm(np.diff(cp, axis=3), axis=-1).sum(axis=3).max(axis=2)
        short = np.minimum(side_s, side_t)
        lim = FLATTEN_SAG_FRACTION * short
        # A sliver (a knot just inside the face's bound) would ask for many pieces against
        # its tiny side, and its row or column would split every patch of the face for
        # it: patches much narrower than the face's typical one do not vote
        votes = short >= FLATTEN_SLIVER_FRACTION * np.median(short)
        counts = []
        for axis, cells in ((2, 1), (3, 0)):
            sag = _curve_sag(cp, axis)
            k = np.ones(cp.shape[:2])
            bow = votes & (lim > 0.0) & (sag > lim)
            k[bow] = np.ceil(np.sqrt(sag[bow] / lim[bow]))
            counts.append(np.minimum(k.max(axis=cells), MAX_FLATTEN_SPLITS).astype(np.int64))
        ku, kv = counts
        if ((ku == 1).all() and (kv == 1).all()) or \
                int(ku.sum()) * int(kv.sum()) > MAX_PATCHES_PER_FACE:
            break
        cp, ug, vg = _split_grid(cp, ug, vg, ku, kv)
    return cp, ug, vg


def _split_grid(cp, ug, vg, ku, kv):
    """Split column i of a patch grid into ku[i] pieces along s, row j into kv[j] along t."""
    # Columns: split along s
    cols, nodes_u = [], []
    for i in range(cp.shape[0]):
        pieces = _split_pieces(np.moveaxis(cp[i], 1, 0), int(ku[i]))   # (4 s, nv, 4 t, 3)
        cols += [np.moveaxis(q, 0, 1) for q in pieces]
        nodes_u.append(np.linspace(ug[i], ug[i + 1], int(ku[i]) + 1)[:-1])
    cp = np.stack(cols)
    ug = np.concatenate(nodes_u + [ug[-1:]])
    # Rows: split along t
    rows, nodes_v = [], []
    for j in range(cp.shape[1]):
        pieces = _split_pieces(np.moveaxis(cp[:, j], 2, 0), int(kv[j]))  # (4 t, nu, 4 s, 3)
        rows += [np.moveaxis(q, 0, 2) for q in pieces]
        nodes_v.append(np.linspace(vg[j], vg[j + 1], int(kv[j]) + 1)[:-1])
    cp = np.ascontiguousarray(np.stack(rows, axis=1))
    vg = np.concatenate(nodes_v + [vg[-1:]])
    return cp, ug, vg


def net_uv_scale(cp, param_map):
    """Upper bounds of |dS/du| and |dS/dv| over patches: (2,) float.

    ``dS/ds = 3 sum (P_{i+1,j} - P_ij) B2_i(s) B3_j(t)`` is bounded by 3 max |difference|,
    and ``dS/du = dS/ds / (u1 - u0)``.
    """
    du = param_map[:, 1] - param_map[:, 0]
    dv = param_map[:, 3] - param_map[:, 2]
    su = 3.0 * np.linalg.norm(np.diff(cp, axis=1), axis=-1).max(axis=(1, 2)) / du
    sv = 3.0 * np.linalg.norm(np.diff(cp, axis=2), axis=-1).max(axis=(1, 2)) / dv
    return np.array([su.max(), sv.max()])


def grid_nodes(breaks, counts):
    """Nodes of intervals ``breaks[k]..breaks[k+1]`` each split uniformly in ``counts[k]``.

    Parameters
    ----------
    breaks : (k+1,) float
    counts : (k,) int

    Returns
    -------
    (sum(counts) + 1,) float
    """
    parts = [np.linspace(breaks[k], breaks[k + 1], counts[k] + 1)[:-1]
             for k in range(len(counts))]
    return np.concatenate(parts + [breaks[-1:]])


def merge_breaks(lo, hi, knots, rel):
    """Breakpoints ``lo < k < hi`` with neighbours closer than ``rel (hi - lo)`` merged."""
    eps = rel * (hi - lo)
    inner = np.sort(np.asarray([k for k in knots if lo + eps < k < hi - eps], float))
    out = [lo]
    for k in inner:
        if k - out[-1] > eps:
            out.append(float(k))
    if hi - out[-1] <= eps:
        out.pop()
    out.append(hi)
    return np.array(out)


# --------------------------------------------------------------------------------------
# OCCT evaluation
# --------------------------------------------------------------------------------------

def eval_points(ad, u, v):
    """OCCT surface points at paired (u, v): (n,) float, (n,) float -> (n, 3) float."""
    return np.array([ad.Value(a, b).Coord() for a, b in zip(u.tolist(), v.tolist())],
                    dtype=np.float64).reshape(-1, 3)


def eval_grid(ad, ug, vg):
    """OCCT surface points on a tensor grid: (m,), (n,) -> (m, n, 3) float."""
    vl = vg.tolist()
    return np.array([[ad.Value(a, b).Coord() for b in vl] for a in ug.tolist()],
                    dtype=np.float64).reshape(len(ug), len(vg), 3)


def eval_grid_d2(ad, ug, vg):
    """Point, S_u, S_v and S_uv on a tensor grid: four (m, n, 3) float arrays.

    Surfaces whose second derivatives OCCT refuses (an offset of a C1 surface, a C1
    spline) get the twist from a central difference of S_u in v instead (step
    ``TWIST_FD_STEP_REL`` of the v-range); the fit error is measured either way.
    """
    p, d1u, d1v = gp_Pnt(), gp_Vec(), gp_Vec()
    d2u, d2v, d2uv = gp_Vec(), gp_Vec(), gp_Vec()
    h = tolerances.TWIST_FD_STEP_REL * (vg[-1] - vg[0])
    out = []
    vl = vg.tolist()
    for a in ug.tolist():
        for b in vl:
            try:
                ad.D2(a, b, p, d1u, d1v, d2u, d2v, d2uv)
                twist = d2uv.Coord()
            except Exception:
                ad.D1(a, b + h, p, d1u, d1v)
                hi = np.array(d1u.Coord())
                ad.D1(a, b - h, p, d1u, d1v)
                twist = tuple((hi - np.array(d1u.Coord())) / (2.0 * h))
                ad.D1(a, b, p, d1u, d1v)
            out.append(p.Coord() + d1u.Coord() + d1v.Coord() + twist)
    arr = np.array(out, dtype=np.float64).reshape(len(ug), len(vg), 4, 3)
    return arr[:, :, 0], arr[:, :, 1], arr[:, :, 2], arr[:, :, 3]


def patch_errors(cp, ug, vg, ad, samples=FIT_SAMPLES):
    """Distance between patches and OCCT's surface on a per-patch sample grid.

    Parameters
    ----------
    cp : (nu, nv, 4, 4, 3) float
    ug : (nu+1,) float
    vg : (nv+1,) float
    ad : BRepAdaptor_Surface
    samples : (k,) float
        s (and t) of the samples in every patch, including 0 and 1.

    Returns
    -------
    (nu, nv, k, k) float
    """
    nu, nv = cp.shape[:2]
    k = len(samples)
    us = (ug[:-1, None] + np.diff(ug)[:, None] * samples[None, :])      # (nu, k)
    vs = (vg[:-1, None] + np.diff(vg)[:, None] * samples[None, :])
    ref = eval_grid(ad, us.reshape(-1), vs.reshape(-1)).reshape(nu, k, nv, k, 3)
    got = bezier_eval(cp.reshape(-1, 4, 4, 3), samples, samples).reshape(nu, nv, k, k, 3)
    return np.linalg.norm(got - ref.transpose(0, 2, 1, 3, 4), axis=-1)


# --------------------------------------------------------------------------------------
# Faces -> patches
# --------------------------------------------------------------------------------------

def _weights_constant(weights_array) -> bool:
    w = np.array([weights_array.Value(i, j)
                  for i in range(weights_array.LowerRow(), weights_array.UpperRow() + 1)
                  for j in range(weights_array.LowerCol(), weights_array.UpperCol() + 1)])
    return bool(np.ptp(w) <= tolerances.WEIGHT_EQUAL_REL * np.abs(w).max())


def _polynomial_bspline(ad):
    """The face's surface as a polynomial Geom_BSplineSurface of degree <= 3, or None."""
    typ = ad.GetType()
    if typ == GeomAbs_BSplineSurface:
        bs = ad.BSpline()
    elif typ == GeomAbs_BezierSurface:
        bz = ad.Bezier()
        if bz.UDegree() > 3 or bz.VDegree() > 3:
            return None
        if (bz.IsURational() or bz.IsVRational()) and not _weights_constant(bz.Weights()):
            return None
        bs = GeomConvert.SurfaceToBSplineSurface_s(bz)
    else:
        return None
    if bs.UDegree() > 3 or bs.VDegree() > 3:
        return None
    if (bs.IsURational() or bs.IsVRational()) and not _weights_constant(bs.Weights()):
        return None
    return bs


def exact_bspline_patches(bs, bounds):
    """Bezier extraction of a polynomial B-spline over ``bounds``, elevated to bicubic.

    Parameters
    ----------
    bs : Geom_BSplineSurface, polynomial, degrees <= 3
    bounds : (4,) float

    Returns
    -------
    cp : (nu, nv, 4, 4, 3) float
    ug : (nu+1,) float, vg : (nv+1,) float
        Parameter breakpoints of the patch grid.
    """
    u0, u1, v0, v1 = bounds
    ptol = tolerances.KNOT_MERGE_REL * max(u1 - u0, v1 - v0)
    conv = GeomConvert_BSplineSurfaceToBezierSurface(bs, u0, u1, v0, v1, ptol)
    nu, nv = conv.NbUPatches(), conv.NbVPatches()
    uk, vk = TColStd_Array1OfReal(1, nu + 1), TColStd_Array1OfReal(1, nv + 1)
    conv.UKnots(uk)
    conv.VKnots(vk)
    arr = TColGeom_Array2OfBezierSurface(1, nu, 1, nv)
    conv.Patches(arr)
    cp = np.empty((nu, nv, 4, 4, 3))
    for i in range(nu):
        for j in range(nv):
            bz = arr.Value(i + 1, j + 1)
            bz.Increase(3, 3)  # degree elevation: exact
            cp[i, j] = [[bz.Pole(a + 1, b + 1).Coord() for b in range(4)] for a in range(4)]
    ug = np.array([uk.Value(i + 1) for i in range(nu + 1)])
    vg = np.array([vk.Value(j + 1) for j in range(nv + 1)])
    return cp, ug, vg


def plane_patch(ad, bounds):
    """One flat bicubic patch over ``bounds``: control points at the thirds, exact."""
    u0, u1, v0, v1 = bounds
    ug = np.array([u0, u1])
    vg = np.array([v0, v1])
    pts = eval_grid(ad, np.linspace(u0, u1, 4), np.linspace(v0, v1, 4))
    return pts[None, None], ug, vg


def _knots_of(ad, direction):
    """Parameter values where the surface is only piecewise smooth (knots), per direction.

    Direction 0 is u, 1 is v.  B-spline surfaces give their knots; revolutions (v) and
    extrusions (u) those of their basis curve; offsets those of their basis surface.
    """
    typ = ad.GetType()
    try:
        if typ == GeomAbs_BSplineSurface:
            bs = ad.BSpline()
            n = bs.NbUKnots() if direction == 0 else bs.NbVKnots()
            get = bs.UKnot if direction == 0 else bs.VKnot
            return [get(i) for i in range(1, n + 1)]
        if typ == GeomAbs_SurfaceOfRevolution and direction == 1 or \
                typ == GeomAbs_SurfaceOfExtrusion and direction == 0:
            c = ad.BasisCurve()
            if c.GetType() == GeomAbs_BSplineCurve:
                b = c.BSpline()
                return [b.Knot(i) for i in range(1, b.NbKnots() + 1)]
            return []
        if typ == GeomAbs_OffsetSurface:
            return _knots_of(ad.BasisSurface(), direction)
    except Exception:  # a basis OCCT cannot hand out: no breakpoints, the fit still works
        return []
    return []


def _initial_counts(ad, breaks, direction):
    """Cells per breakpoint interval to start from: 8 per period in periodic directions."""
    periodic = ad.IsUPeriodic() if direction == 0 else ad.IsVPeriodic()
    lengths = np.diff(breaks)
    if periodic:
        period = ad.UPeriod() if direction == 0 else ad.VPeriod()
        return np.maximum(1, np.ceil(8.0 * lengths / period)).astype(np.int64)
    return np.ones(len(lengths), dtype=np.int64)


def _refine_counts(counts, breaks_nodes_owner, demand, target):
    """New counts per interval from each cell's error demand (4th-order convergence)."""
    new = counts.copy()
    for k in range(len(counts)):
        d = demand[breaks_nodes_owner == k].max()
        if d > target:
            f = (d / target) ** 0.25 * 1.1
            new[k] = max(counts[k] + 1, int(math.ceil(counts[k] * min(f, 16.0))))
    return new


def hermite_fit(ad, bounds, tol, snap):
    """Bicubic Hermite fit of a surface over ``bounds`` to the tolerance ``tol``.

    The grid is a tensor grid whose lines include the surface's knots; each knot interval
    is split uniformly, separately in u and v.  After every round the error is measured on
    :data:`FIT_SAMPLES` in every patch: along the patch edges it is the 1D Hermite error of
    one direction only, which says which direction needs more cells; the interior error
    is split between the directions in proportion.  Cells shrink like (target/error)^(1/4).

    Returns
    -------
    cp : (nu, nv, 4, 4, 3) float
    ug, vg : grid nodes
    err : float
        Largest measured error (mm).
    converged : bool
    """
    target = tolerances.FIT_TARGET_FRACTION * tol
    breaks = [merge_breaks(bounds[0], bounds[1], _knots_of(ad, 0), tolerances.KNOT_MERGE_REL),
              merge_breaks(bounds[2], bounds[3], _knots_of(ad, 1), tolerances.KNOT_MERGE_REL)]
    counts = [_initial_counts(ad, breaks[0], 0), _initial_counts(ad, breaks[1], 1)]
    best = None
    for _ in range(MAX_FIT_ROUNDS):
        ug, vg = grid_nodes(breaks[0], counts[0]), grid_nodes(breaks[1], counts[1])
        S, Su, Sv, Suv = eval_grid_d2(ad, ug, vg)
        cp = snap_patch_grid(hermite_patches(S, Su, Sv, Suv, ug, vg), snap)
        e = patch_errors(cp, ug, vg, ad)
        err = float(e.max())
        best = (cp, ug, vg, err)
        if err <= target:
            return cp, ug, vg, err, True
        # which direction: edges t = 0, 1 carry u-error only, s = 0, 1 v-error only
        eu = np.maximum(e[:, :, :, 0].max(axis=2), e[:, :, :, -1].max(axis=2))
        ev = np.maximum(e[:, :, 0, :].max(axis=2), e[:, :, -1, :].max(axis=2))
        tot = e.max(axis=(2, 3))
        both = eu + ev
        share = np.where(both > 0.0, eu / np.where(both > 0.0, both, 1.0), 0.5)
        demand_u = np.maximum(eu, tot * share).max(axis=1)        # per u-cell
        demand_v = np.maximum(ev, tot * (1.0 - share)).max(axis=0)  # per v-cell
        owner_u = np.repeat(np.arange(len(counts[0])), counts[0])
        owner_v = np.repeat(np.arange(len(counts[1])), counts[1])
        new_u = _refine_counts(counts[0], owner_u, demand_u, target / 2.0)
        new_v = _refine_counts(counts[1], owner_v, demand_v, target / 2.0)
        if np.array_equal(new_u, counts[0]) and np.array_equal(new_v, counts[1]):
            # error not attributable to a direction (should not happen): refine both
            new_u, new_v = counts[0] * 2, counts[1] * 2
        if new_u.sum() * new_v.sum() > MAX_PATCHES_PER_FACE:
            # Take the largest part of this refinement that the limit allows (until no
            # cell can grow any more), not none of it
            f = math.sqrt(MAX_PATCHES_PER_FACE / float(new_u.sum() * new_v.sum()))
            new_u = np.maximum(counts[0], np.floor(new_u * f).astype(counts[0].dtype))
            new_v = np.maximum(counts[1], np.floor(new_v * f).astype(counts[1].dtype))
            if (new_u.sum() * new_v.sum() > MAX_PATCHES_PER_FACE
                    or (np.array_equal(new_u, counts[0]) and np.array_equal(new_v, counts[1]))):
                break
        counts = [new_u, new_v]
    cp, ug, vg, err = best
    return cp, ug, vg, err, False


def face_uv_bounds(face, ad, loops):
    """(umin, umax, vmin, vmax) of the face: OCCT's exact wire bounds united with the
    sampled loops, clamped to the surface's own domain in non-periodic directions."""
    try:
        b = np.array(ShapeAnalysis.GetFaceUVBounds_s(face), dtype=float)
    except Exception:
        b = np.array(BRepTools.UVBounds_s(face), dtype=float)
    if loops:
        allp = np.concatenate(loops)
        b = np.array([min(b[0], allp[:, 0].min()), max(b[1], allp[:, 0].max()),
                      min(b[2], allp[:, 1].min()), max(b[3], allp[:, 1].max())])
    s = BRep_Tool.Surface_s(face)
    su0, su1, sv0, sv1 = s.Bounds()
    inf = Precision.IsInfinite_s
    if not ad.IsUPeriodic() and not (inf(su0) or inf(su1)):
        b[0], b[1] = max(b[0], su0), min(b[1], su1)
    if not ad.IsVPeriodic() and not (inf(sv0) or inf(sv1)):
        b[2], b[3] = max(b[2], sv0), min(b[3], sv1)
    return b


def surface_evaluator(ad):
    """Batch evaluation ``uv (n, 2) -> (n, 3)`` of the face's surface.

    Planes use OCCT's own plane frame, ``S(u, v) = O + u X + v Y`` (what OCCT's ``Value``
    computes), in numpy; every other surface calls OCCT per point.
    """
    if ad.GetType() == GeomAbs_Plane:
        pos = ad.Plane().Position()
        o = np.array(pos.Location().Coord())
        x = np.array(pos.XDirection().Coord())
        y = np.array(pos.YDirection().Coord())
        return lambda uv: o + uv[:, :1] * x + uv[:, 1:2] * y
    return lambda uv: eval_points(ad, uv[:, 0], uv[:, 1])


def _pcurve_points(c2d, t):
    return np.array([c2d.Value(x).Coord() for x in t.tolist()], dtype=np.float64).reshape(-1, 2)


def sample_pcurve(c2d, surf, t0, t1, chord_tol, linear):
    """Points of a pcurve from t0 to t1 (either order), uniform in t, dense enough that
    every chord, mapped to 3D, stays within ``chord_tol`` of the curve.

    The chord error of a smooth curve sampled with n uniform segments falls like 1/n^2:
    n is derived from the error measured at a coarse sampling, then the error of the
    chosen sampling is measured again (midpoint of every chord: 3D distance between the
    surface point of the curve and that of the chord) and n raised until it holds.

    Returns
    -------
    (n+1, 2) float
    """
    if linear:  # a straight pcurve is its own chord in (u, v)
        return _pcurve_points(c2d, np.array([t0, t1]))
    n = 8
    for _ in range(8):
        t = np.linspace(t0, t1, n + 1)
        pts = _pcurve_points(c2d, t)
        mid_curve = surf(_pcurve_points(c2d, 0.5 * (t[:-1] + t[1:])))
        mid_chord = surf(0.5 * (pts[:-1] + pts[1:]))
        err = float(np.linalg.norm(mid_curve - mid_chord, axis=1).max())
        if err <= chord_tol or n >= MAX_TRIM_SEGMENTS:
            return pts
        n = min(MAX_TRIM_SEGMENTS, max(2 * n, int(math.ceil(n * math.sqrt(err / chord_tol) * 1.1))))
    return pts


def face_loops(face, ad, chord_tol):
    """Boundary loops of a face in (u, v), outer first, each closed (first == last point).

    Every wire is walked with BRepTools_WireExplorer (edge order), each edge's pcurve in
    the edge's orientation (seam edges get the pcurve of their side, degenerate edges at
    poles their line in (u, v)), sampled to the chord tolerance in 3D.

    Returns
    -------
    loops : list of (n, 2) float
    gaps : float
        Largest (u, v) gap between consecutive edges, mapped to 3D (mm).
    edge_gap : float
        Largest :func:`edge_gap` of its edges (mm).
    """
    outer = BRepTools.OuterWire_s(face)
    wires = []
    exp = TopExp_Explorer(face, TopAbs_WIRE)
    while exp.More():
        w = TopoDS.Wire_s(exp.Current())
        if not outer.IsNull() and w.IsSame(outer):
            wires.insert(0, w)
        else:
            wires.append(w)
        exp.Next()
    loops, gap, off = [], 0.0, 0.0
    surf = surface_evaluator(ad)
    for w in wires:
        pts = []
        we = BRepTools_WireExplorer(w, face)
        while we.More():
            e = we.Current()
            c2d = BRepAdaptor_Curve2d(e, face)
            t0, t1 = c2d.FirstParameter(), c2d.LastParameter()
            if e.Orientation() == TopAbs_REVERSED:
                t0, t1 = t1, t0
            seg = sample_pcurve(c2d, surf, t0, t1, chord_tol, c2d.GetType() == GeomAbs_Line)
            off = max(off, edge_gap(e, c2d, surf, chord_tol))
            if pts:
                gap = max(gap, float(np.linalg.norm(np.diff(surf(np.array([pts[-1], seg[0]])),
                                                            axis=0))))
            pts.extend(seg)
            we.Next()
        if len(pts) < 3:
            continue
        arr = np.array(pts, dtype=np.float64)
        if not np.array_equal(arr[0], arr[-1]):
            gap = max(gap, float(np.linalg.norm(np.diff(surf(arr[[-1, 0]]), axis=0))))
            arr = np.vstack([arr, arr[:1]])
        loops.append(arr)
    return loops, gap, off


#: Points per edge at which :func:`edge_gap` compares the edge's 3D curve with the face
#: (BRepCheck's own SameParameter test uses 23).
EDGE_GAP_SAMPLES = 23


def edge_gap(edge, c2d, surf, small) -> float:
    """Largest distance (mm) from the face's boundary, S(p(t)) at ``EDGE_GAP_SAMPLES``
    equally spaced t of the edge's pcurve p, to the edge's 3D curve C: |S(p(t)) - C(t)|
    (the edge being SameParameter, as BRepCheck requires), or, where that exceeds
    ``small`` (mm: the trims' chord tolerance, below which no distance matters), the
    distance to the nearest point of C (a pcurve running the other way, as on a face whose
    orientation OCCT's reader repaired with an edge tolerance as long as the edge, is as
    close to C as it looks); an edge that is not SameParameter gets its OCCT tolerance,
    which bounds the distance, and a degenerate one (a pole) :func:`pole_spread`.

    A CAD system may leave its faces apart by up to its edge tolerance (a sewn model's
    1e-2 mm, say) and still call the solid closed: the solid is then only defined to
    about that gap times its faces' area, which the mass properties must charge.
    """
    if BRep_Tool.Degenerated_s(edge):
        return pole_spread(edge, c2d, surf)
    if not BRep_Tool.SameParameter_s(edge):
        return float(BRep_Tool.Tolerance_s(edge))
    curve = BRepAdaptor_Curve(edge)
    t = np.linspace(c2d.FirstParameter(), c2d.LastParameter(), EDGE_GAP_SAMPLES)
    on_face = surf(_pcurve_points(c2d, t))
    on_edge = np.array([curve.Value(x).Coord() for x in t.tolist()], dtype=np.float64)
    dist = np.linalg.norm(on_face - on_edge, axis=1)
    # Where that is not small, measure to the nearest point of the curve instead (its
    # interior extrema, and its two ends)
    far = np.flatnonzero(dist > small)
    if far.size:
        ends = on_edge[[0, -1]]
        for i in far.tolist():
            p = on_face[i]
            best = float(np.linalg.norm(ends - p, axis=1).min())
            ext = Extrema_ExtPC(gp_Pnt(*p.tolist()), curve)
            if ext.IsDone():
                for k in range(1, ext.NbExt() + 1):
                    best = min(best, math.sqrt(ext.SquareDistance(k)))
            dist[i] = min(dist[i], best)
    return float(dist.max())


def pole_spread(edge, c2d, surf) -> float:
    """Largest distance (mm) from a degenerate edge's vertex of the face's boundary along
    the edge's pcurve, S(p(t)) at ``EDGE_GAP_SAMPLES`` equally spaced t.

    A degenerate edge stands for a pole, where the face's boundary shrinks to the vertex:
    the distance is then round-off.  A file can call a real edge degenerate (a FreeCAD
    export's blind hole whose top circle, of radius 0.52 mm, is marked so, with no face
    to close the hole): OCCT's topology then calls the shell closed, and the face's
    boundary there is a curve that no other face meets.
    """
    p = np.array(BRep_Tool.Pnt_s(TopExp.FirstVertex_s(edge)).Coord(), dtype=np.float64)
    t = np.linspace(c2d.FirstParameter(), c2d.LastParameter(), EDGE_GAP_SAMPLES)
    return float(np.linalg.norm(surf(_pcurve_points(c2d, t)) - p, axis=1).max())


def false_pole(solid, scale):
    """The worst degenerate edge of ``solid`` that is not a point, or None.

    A degenerate edge whose face's boundary reaches farther from its vertex
    (:func:`pole_spread`) than ``tolerances.POLE_OPEN_REL`` of ``scale`` (the solid's
    diagonal, mm) leaves the shell open there, whatever OCCT's topology says.  (Not the
    vertex's tolerance: OCCT's reader widens it to cover the spread, to 0.52 mm on the
    file that showed this.)

    Returns
    -------
    None, or (spread (mm), surface type of the face)
    """
    worst = None
    for f in _explore(solid, TopAbs_FACE):
        face = TopoDS.Face_s(f)
        edges = [TopoDS.Edge_s(e) for e in _explore(face, TopAbs_EDGE)]
        edges = [e for e in edges if BRep_Tool.Degenerated_s(e)]
        if not edges:
            continue
        ad = BRepAdaptor_Surface(face)
        surf = surface_evaluator(ad)
        for e in edges:
            spread = pole_spread(e, BRepAdaptor_Curve2d(e, face), surf)
            if spread > tolerances.POLE_OPEN_REL * scale and (worst is None or spread > worst[0]):
                worst = (spread, SURFACE_TYPES.get(ad.GetType(), "other"))
    return worst


def face_patches(face, tol, snap=None):
    """Convert one OCCT face (location applied) to bicubic patches and trim loops.

    Parameters
    ----------
    face : TopoDS_Face
    tol : float
        Absolute fit tolerance (mm).
    snap : float, optional
        Seam / degenerate-edge closing distance (default ``SEAM_SNAP_FRACTION * tol``).

    Returns
    -------
    dict with keys ``surface_type`` (str), ``bounds`` (4,), ``loops`` (list of (n, 2)),
    ``cp`` (nu, nv, 4, 4, 3), ``ug`` (nu+1,), ``vg`` (nv+1,), ``fit_error`` (float),
    ``exact`` (bool), ``converged`` (bool), ``loop_gap`` (float, mm), ``edge_gap``
    (float, mm).
    """
    if snap is None:
        snap = tolerances.SEAM_SNAP_FRACTION * tol
    ad = BRepAdaptor_Surface(face, False)
    typ = SURFACE_TYPES.get(ad.GetType(), "other")
    loops, gap, off = face_loops(face, ad, tolerances.TRIM_CHORD_FRACTION * tol)
    bounds = face_uv_bounds(face, ad, loops)
    if not np.all(np.isfinite(bounds)) or any(Precision.IsInfinite_s(float(b)) for b in bounds) or \
            bounds[1] <= bounds[0] or bounds[3] <= bounds[2]:
        raise ValueError(f"{typ} face without finite (u, v) bounds {bounds.tolist()}")
    if not loops:  # natural bounds: the whole (u, v) box
        u0, u1, v0, v1 = bounds
        loops = [np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1], [u0, v0]])]
    exact, converged = False, True
    if typ == "plane":
        cp, ug, vg = plane_patch(ad, bounds)
        exact = True
    else:
        bs = _polynomial_bspline(ad)
        if bs is not None:
            cp, ug, vg = exact_bspline_patches(bs, bounds)
            exact = True
    if exact:
        snap_patch_grid(cp, snap)
        err = float(patch_errors(cp, ug, vg, ad).max())
    else:
        cp, ug, vg, err, converged = hermite_fit(ad, bounds, tol, snap)
    # Split bowed patches (the same surface: the measured fit error stands), then close
    # seams and poles again: a split's convex combinations of a collapsed edge's equal
    # points can differ from them by rounding
    cp, ug, vg = flatten_grid(cp, ug, vg)
    snap_patch_grid(cp, snap)
    cp, ug, vg = refine_degenerate_edges(cp, ug, vg)
    snap_patch_grid(cp, snap)
    return dict(surface_type=typ, bounds=bounds, loops=loops, cp=cp, ug=ug, vg=vg,
                fit_error=err, exact=exact, converged=converged, loop_gap=gap,
                edge_gap=off)


# --------------------------------------------------------------------------------------
# Trim classification
# --------------------------------------------------------------------------------------

def trim_arrays(faces):
    """Index the loop segments of ``faces`` for :func:`contains_kernel`.

    The segments of a face are sorted into ``nb`` horizontal bins of equal height over
    the face's v-range; a segment is listed in every bin its v-extent touches, so the
    segments that can cross the line ``v = y`` are all in the bin holding y.

    Returns
    -------
    seg : (S, 4) float
        Segments ``(u_a, v_a, u_b, v_b)`` of all loops.
    face_bins : (F, 3) float
        ``(v0, h, nb)`` of the face's bins (v0 = lowest v, h = bin height).
    face_bin_ptr : (F+1,) int
        The bins of face f are ``face_bin_ptr[f] .. face_bin_ptr[f+1]-1``.
    bin_ptr : (B+1,) int
        Bin b lists ``bin_seg[bin_ptr[b] : bin_ptr[b+1]]``.
    bin_seg : (M,) int
        Segment indices into ``seg``.
    uv_scale : (F, 2) float
    """
    segs, face_bins, face_bin_ptr, bin_ptr, bin_seg = [], [], [0], [0], []
    n_seg = 0
    for f in faces:
        fs = np.concatenate([np.hstack([lp[:-1], lp[1:]]) for lp in f.loops]) \
            if f.loops else np.zeros((0, 4))
        lo = np.minimum(fs[:, 1], fs[:, 3])
        hi = np.maximum(fs[:, 1], fs[:, 3])
        v0 = float(lo.min()) if len(fs) else 0.0
        v1 = float(hi.max()) if len(fs) else 0.0
        nb = int(min(MAX_TRIM_BINS, max(1, len(fs) // TRIM_SEGMENTS_PER_BIN)))
        h = (v1 - v0) / nb if v1 > v0 else 1.0
        k0 = np.clip(np.floor((lo - v0) / h), 0, nb - 1).astype(np.int64)
        k1 = np.clip(np.floor((hi - v0) / h), 0, nb - 1).astype(np.int64)
        # segment i goes into bins k0[i] .. k1[i]
        reps = k1 - k0 + 1
        seg_ids = np.repeat(np.arange(len(fs)), reps)
        offset_in_run = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
        bins = np.repeat(k0, reps) + offset_in_run
        order = np.argsort(bins, kind="stable")
        counts = np.bincount(bins, minlength=nb)
        bin_seg.append(seg_ids[order] + n_seg)
        bin_ptr.extend((bin_ptr[-1] + np.cumsum(counts)).tolist())
        face_bins.append((v0, h, nb))
        face_bin_ptr.append(face_bin_ptr[-1] + nb)
        segs.append(fs)
        n_seg += len(fs)
    return (np.concatenate(segs).astype(np.float64) if segs else np.zeros((0, 4)),
            np.array(face_bins, np.float64).reshape(-1, 3),
            np.array(face_bin_ptr, np.int64), np.array(bin_ptr, np.int64),
            np.concatenate(bin_seg).astype(np.int64) if bin_seg else np.zeros(0, np.int64),
            np.array([f.uv_scale for f in faces], np.float64).reshape(-1, 2))


@njit(cache=True, nogil=True)
def contains_kernel(face_ids, u, v, seg, face_bins, face_bin_ptr, bin_ptr, bin_seg,
                    band_uv, out):
    """Even-odd point-in-loops test with a boundary band (compiled).

    A query is inside when the ray from (u, v) towards +u crosses its face's loops an odd
    number of times (half-open rule in v), or when it lies within the band of a loop:
    distance < 1 after dividing u by ``band_uv[f, 0]`` and v by ``band_uv[f, 1]``.
    Only the segments of the v-bins concerned are visited (see :func:`trim_arrays`).

    Parameters
    ----------
    face_ids : (n,) int
        Negative: an untrimmed patch, always inside.
    u, v : (n,) float
    seg, face_bins, face_bin_ptr, bin_ptr, bin_seg
        From :func:`trim_arrays`.
    band_uv : (F, 2) float
        Band half-width in u and v per face; 0 switches the band off.
    out : (n,) bool
        Written.
    """
    nf = face_bin_ptr.shape[0] - 1
    for k in range(face_ids.shape[0]):
        f = face_ids[k]
        if f < 0:
            out[k] = True
            continue
        if f >= nf:
            out[k] = False
            continue
        x = u[k]
        y = v[k]
        v0 = face_bins[f, 0]
        h = face_bins[f, 1]
        nb = int(face_bins[f, 2])
        first = face_bin_ptr[f]
        # crossings: the bin holding y (none if y is outside the loops' v-range)
        inside = False
        kb = int(math.floor((y - v0) / h))
        if 0 <= kb < nb:
            b = first + kb
            for q in range(bin_ptr[b], bin_ptr[b + 1]):
                i = bin_seg[q]
                ay = seg[i, 1]
                by = seg[i, 3]
                if (ay > y) != (by > y):
                    ax = seg[i, 0]
                    xi = ax + (y - ay) * (seg[i, 2] - ax) / (by - ay)
                    if x < xi:
                        inside = not inside
        if inside:
            out[k] = True
            continue
        # boundary band: the bins within bv of y
        bu = band_uv[f, 0]
        bv = band_uv[f, 1]
        near = False
        if bu > 0.0 and bv > 0.0:
            k0 = max(0, int(math.floor((y - bv - v0) / h)))
            k1 = min(nb - 1, int(math.floor((y + bv - v0) / h)))
            for kk in range(k0, k1 + 1):
                b = first + kk
                for q in range(bin_ptr[b], bin_ptr[b + 1]):
                    i = bin_seg[q]
                    ax = seg[i, 0]
                    ay = seg[i, 1]
                    px = (x - ax) / bu
                    py = (y - ay) / bv
                    dx = (seg[i, 2] - ax) / bu
                    dy = (seg[i, 3] - ay) / bv
                    dd = dx * dx + dy * dy
                    w = 0.0
                    if dd > 0.0:
                        w = (px * dx + py * dy) / dd
                        w = min(1.0, max(0.0, w))
                    qx = px - w * dx
                    qy = py - w * dy
                    if qx * qx + qy * qy < 1.0:
                        near = True
                        break
                if near:
                    break
        out[k] = near


# --------------------------------------------------------------------------------------
# Reading STEP
# --------------------------------------------------------------------------------------

def _one_line(msg) -> str:
    return " ".join(str(msg).split())


def check_step_file(path: str) -> None:
    """Existence, readability, ISO-10303-21 header and END-ISO-10303-21 trailer."""
    if not os.path.exists(path):
        raise CadImportError(f"{path}: file not found")
    if os.path.isdir(path):
        raise CadImportError(f"{path}: is a directory, not a STEP file")
    if not os.path.isfile(path):
        # (a FIFO, a device, a socket: reading one can block or never end)
        raise CadImportError(f"{path}: not a regular file, not a STEP file")
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as fh:
            head = fh.read(4096)
            fh.seek(max(0, size - 4096))
            tail = fh.read()
    except OSError as exc:
        raise CadImportError(f"{path}: cannot read the file ({_one_line(exc)})") from None
    if size == 0:
        raise CadImportError(f"{path}: empty file, not a STEP file")
    if b"ISO-10303-21" not in head[:1024].upper():
        raise CadImportError(f"{path}: not a STEP file (no ISO-10303-21 header)")
    if b"END-ISO-10303-21" not in tail.upper():
        raise CadImportError(f"{path}: truncated STEP file (no END-ISO-10303-21 trailer, "
                             f"{size} bytes)")


#: The start of an entity instance, ``#id =`` (its body runs to the ';' that ends it).
_ENTITY_HEAD = re.compile(rb"#(\d+)\s*=")
#: ...at the start of a piece (after blanks): where a ';' ended the previous entity.
_ENTITY_STARTS = re.compile(rb"\s*#\d+\s*=")


def _entities(text: bytes) -> dict:
    """``{id: body}`` of a STEP file's DATA entities (bytes, as written).

    The text is cut at every ';' and each piece's entity is its body; a ';' inside a
    string ('a;b', as a name may be) leaves an odd count of quotes (STEP writes a quote
    in a string as two), and the entity then goes on into the next piece unless that one
    starts an entity itself (a stray quote from a careless writer must not swallow the
    rest of the file).  Linear in the text: no regular expression has to find the end
    of a string (one that did could take exponential time on a stray quote).
    """
    out = {}
    parts = text.split(b";")
    i, n = 0, len(parts) - 1     # (what follows the last ';' ends no entity)
    while i < n:
        piece = parts[i]
        i += 1
        m = _ENTITY_HEAD.search(piece)
        if m is None:
            continue
        body = piece[m.end():]
        quotes = body.count(b"'")
        while quotes % 2 and i < n and _ENTITY_STARTS.match(parts[i]) is None:
            body += b";" + parts[i]
            quotes += parts[i].count(b"'")
            i += 1
        out[int(m.group(1))] = body
    return out


def _length_units(ents) -> dict:
    """``{id: (NAME as written, id of its factor's measure)}`` of the length
    CONVERSION_BASED_UNITs among the entities ``ents`` (:func:`_entities`)."""
    units = {}
    for k, body in ents.items():
        if b"CONVERSION_BASED_UNIT" in body and b"LENGTH_UNIT" in body:
            m = re.search(rb"CONVERSION_BASED_UNIT\s*\(\s*'([^']*)'\s*,\s*#(\d+)", body)
            if m:
                units[k] = (m.group(1).decode("latin-1"), int(m.group(2)))
    return units


def _nested_length_unit(ents):
    """``(unit, the unit it is defined through)`` where the file's length unit (among its
    entities ``ents``) is a CONVERSION_BASED_UNIT whose factor is a
    LENGTH_MEASURE_WITH_UNIT in *another* conversion-based unit (a FOOT of 12 INCH, legal
    STEP), else None.

    OCCT's reader (7.9) resolves one level only and reads such a file at the wrong scale
    (1 FOOT as 1 mm, 304.8x too small; ``test_nested_length_unit_is_refused`` checks that
    it still does), so load_step refuses it rather than return wrong numbers.
    """
    units = _length_units(ents)
    for name, measure in units.values():
        refs = re.findall(rb"#(\d+)", ents.get(measure, b""))
        inner = units.get(int(refs[-1])) if refs else None
        if inner is not None:
            return name, inner[0]
    return None


def _arguments(body: bytes, keyword: bytes):
    """Top-level arguments of ``keyword(...)`` in an entity body (bytes, stripped), or
    None where the keyword is not there as a call."""
    m = re.search(rb"(?<![A-Z0-9_])" + keyword + rb"\s*\(", body)
    if m is None:
        return None
    args, depth, start, quoted = [], 0, m.end(), False
    for i in range(m.end(), len(body)):
        c = body[i:i + 1]
        if c == b"'":
            quoted = not quoted
        elif quoted:
            continue
        elif c == b"(":
            depth += 1
        elif c == b")":
            if depth == 0:
                args.append(body[start:i].strip())
                return args
            depth -= 1
        elif c == b"," and depth == 0:
            args.append(body[start:i].strip())
            start = i + 1
    return None


def _direction(ents, ref: bytes):
    """The (3,) float of a DIRECTION entity ``#id``, None for ``$`` or a malformed one."""
    m = re.fullmatch(rb"#(\d+)", ref)
    if m is None:
        return None
    body = ents.get(int(m.group(1)), b"")
    nums = re.search(rb"DIRECTION\s*\([^,]*,\s*\(([^)]*)\)", body)
    if nums is None:
        return None
    try:
        v = np.array([float(x) for x in nums.group(1).split(b",")])
    except ValueError:
        return None
    return v if v.shape == (3,) and np.all(np.isfinite(v)) and np.any(v != 0.0) else None


def _base_axis(a1, a2, a3):
    """ISO 10303-42's ``base_axis(3, axis1, axis2, axis3)``: the operator's axes (rows),
    axis3 first, then axis1 and axis2 made orthogonal to it in turn (a None axis takes its
    default).  They can be left-handed: axis2 is projected, not recomputed."""
    def unit(v):
        return v / np.linalg.norm(v)
    d1 = unit(a3) if a3 is not None else np.array([0.0, 0.0, 1.0])
    # first_proj_axis: axis1 (or a default not along d1) less its part along d1
    if a1 is None:
        a1 = np.array([1.0, 0.0, 0.0]) if abs(d1[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    d2 = unit(a1 - (a1 @ d1) * d1)
    # second_proj_axis: axis2 (or d1 x d2) less its parts along d1 and d2
    v = np.cross(d1, d2) if a2 is None else a2
    v = v - (v @ d1) * d1 - (v @ d2) * d2
    return np.array([d2, unit(v), d1])


def _non_rigid_placement(ents):
    """``(entity id, what it does)`` of the first CARTESIAN_TRANSFORMATION_OPERATOR_3D in
    the file (among its entities ``ents``, in file order) that is not a rigid motion (a
    scale other than 1, a mirror: left-handed axes, or a non-uniform one), else None.

    Such an operator can place an assembly instance (in place of an
    ITEM_DEFINED_TRANSFORMATION) or a mapped item.  OCCT's reader (7.9,
    StepToGeom::MakeTransformation3d) builds a right-handed frame from axis1 and axis3 and
    ignores axis2 and the scale: a helper's hunt (session 12) read a mirrored instance as a
    180-degree rotation and a scale of 2 as none, 8x the volume off, with OCCT's own
    values agreeing, so load_step refuses the file rather than return wrong numbers.
    """
    key = b"CARTESIAN_TRANSFORMATION_OPERATOR"
    for k, body in ents.items():
        if key + b"_3D" not in body:
            continue
        if b"NON_UNIFORM" in body:
            return k, "scales unevenly"
        op = _arguments(body, key)
        if op is not None:
            # complex form: (name, description,) axis1, axis2, local_origin, scale in the
            # supertype, axis3 in the _3D partial entity
            a3 = _arguments(body, key + b"_3D")
            fields = op[-4:] + (a3[-1:] if a3 else [b"$"])
        else:
            fields = (_arguments(body, key + b"_3D") or [])[-5:]
        if len(fields) != 5:
            continue
        a1, a2, _, sc, a3 = fields
        try:
            scale = 1.0 if sc == b"$" else float(sc)
        except ValueError:
            continue
        if not math.isclose(scale, 1.0, rel_tol=tolerances.STEP_SCALE_ONE_REL):
            return k, f"scales by {scale:g}"
        dirs = [_direction(ents, a) for a in (a1, a2, a3)]
        if any(d is None and a != b"$" for d, a in zip(dirs, (a1, a2, a3))):
            continue
        if np.linalg.det(_base_axis(*dirs)) < 0.0:
            return k, "mirrors (its axes are left-handed)"
    return None


_UNIT_NAMES = {"MILLIMETRE": "millimetre", "MILLIMETER": "millimetre", "MM": "millimetre",
               "METRE": "metre", "METER": "metre", "M": "metre", "INCH": "inch",
               "IN": "inch", "FOOT": "foot", "FT": "foot", "CENTIMETRE": "centimetre",
               "CENTIMETER": "centimetre", "CM": "centimetre", "MICROMETRE": "micrometre",
               "MICROMETER": "micrometre", "MICRON": "micrometre", "UM": "micrometre",
               "KILOMETRE": "kilometre", "KILOMETER": "kilometre", "KM": "kilometre",
               "MILE": "mile", "NANOMETRE": "nanometre", "NANOMETER": "nanometre"}


#: Millimetres per unit of the names above.
_UNIT_MM = {"millimetre": 1.0, "metre": 1e3, "inch": 25.4, "foot": 304.8, "centimetre": 10.0,
            "micrometre": 1e-3, "kilometre": 1e6, "mile": 1609344.0, "nanometre": 1e-6}

#: SI prefixes (ISO 10303-41 si_prefix) as powers of ten.
_SI_PREFIX = {b"EXA": 18, b"PETA": 15, b"TERA": 12, b"GIGA": 9, b"MEGA": 6, b"KILO": 3,
              b"HECTO": 2, b"DECA": 1, b"DECI": -1, b"CENTI": -2, b"MILLI": -3,
              b"MICRO": -6, b"NANO": -9, b"PICO": -12, b"FEMTO": -15, b"ATTO": -18}


#: An SI length unit: SI_UNIT(prefix or $, .METRE.), the prefix in group 2.
_SI_METRE = re.compile(rb"SI_UNIT\s*\(\s*(\$|\.([A-Z]+)\.)\s*,\s*\.METRE\.\s*\)")


def _length_unit_factors(ents) -> dict:
    """``{NAME (upper case): millimetres}`` of the file's length CONVERSION_BASED_UNITs
    (among its entities ``ents``) whose factor is a LENGTH_MEASURE_WITH_UNIT in an SI unit
    (what OCCT's reader applies; the nested ones are :func:`_nested_length_unit`'s)."""
    out = {}
    for name, measure_id in _length_units(ents).values():
        measure = ents.get(measure_id, b"")
        # (the value typed, LENGTH_MEASURE(25.4), or bare, 25.4: both are written)
        v = re.search(rb"MEASURE_WITH_UNIT\s*\(\s*(?:[A-Z_]+\s*\(\s*)?([-+0-9.EeDd]+)\s*\)?"
                      rb"\s*,\s*#(\d+)", measure)
        if v is None:
            continue
        si = _SI_METRE.search(ents.get(int(v.group(2)), b""))
        if si is None:
            continue
        try:
            value = float(v.group(1).replace(b"D", b"E").replace(b"d", b"e"))
        except ValueError:
            continue
        power = 0 if si.group(2) is None else _SI_PREFIX.get(si.group(2))
        if power is None or not (math.isfinite(value) and value > 0.0):
            continue
        out[name.strip().upper()] = value * 10.0 ** power * 1e3
    return out


def _unit_labels(raw_names, factors) -> tuple:
    """The file's unit names for people, and warnings: a conversion-based unit whose
    factor is not its name's (an INCH defined as 10 mm) is labelled with its factor,
    which is what the reader applies."""
    labels, warnings = [], []
    for raw in raw_names:
        name = _UNIT_NAMES.get(raw.upper(), raw.lower())
        f = factors.get(raw.upper())
        std = _UNIT_MM.get(name)
        if f is not None and (std is None or not math.isclose(
                f, std, rel_tol=tolerances.STEP_UNIT_FACTOR_REL)):
            if std is not None:
                warnings.append(f"the file's length unit {raw!r} is defined as {f:.6g} mm, "
                                f"not {std:.6g} mm; its lengths are read as the file "
                                f"defines them")
            name = f"{name} ({f:.6g} mm)"
        if name and name not in labels:
            labels.append(name)
    return labels, warnings


def _file_unit(reader):
    """Length unit names the file declares, as written (:func:`_unit_labels` names them)."""
    lengths, angles, solid_angles = (TColStd_SequenceOfAsciiString() for _ in range(3))
    reader.FileUnits(lengths, angles, solid_angles)
    names = []
    for i in range(1, lengths.Length() + 1):
        raw = lengths.Value(i).ToCString().strip().strip(".")
        if raw and raw not in names:
            names.append(raw)
    return names


#: The geometric items that make a solid (or the shell a solid is sewn from).
_SOLID_ITEM = re.compile(rb"\s*(MANIFOLD_SOLID_BREP|BREP_WITH_VOIDS|FACETED_BREP|"
                         rb"SHELL_BASED_SURFACE_MODEL)\s*\(")
_REPRESENTATION = re.compile(rb"\s*([A-Z0-9_]*REPRESENTATION)\s*\(")


def _length_unit_name(body: bytes):
    """The name of a length unit entity as OCCT's ``FileUnits`` gives it ('millimetre'
    for SI_UNIT(.MILLI.,.METRE.), the name as written for a CONVERSION_BASED_UNIT), or
    None for another kind of unit."""
    if b"LENGTH_UNIT" not in body:
        return None
    m = re.search(rb"CONVERSION_BASED_UNIT\s*\(\s*'([^']*)'", body)
    if m:
        return m.group(1).decode("latin-1").strip()
    m = _SI_METRE.search(body)
    if m:
        return ("" if m.group(2) is None else m.group(2).decode().lower()) + "metre"
    return None


def _solid_length_units(ents) -> list:
    """Length unit names (as :func:`_file_unit` gives them) of the representation
    contexts that hold the file's solids (among its entities ``ents``), in file order.

    A file can declare a unit per context: an Autodesk Inventor assembly places its part
    in an inch context while the part's B-rep is in millimetres.  OCCT's ``FileUnits``
    names the first context's, and converts each representation by its own, so the
    solids' unit is the one a user means by "the file's unit"."""
    # (solids first: a shell model may be open surfaces, skipped on import, in another
    # context; its unit counts only where the file has no solid, as its closed shells
    # are then what becomes solids)
    kind = {k: m.group(1) for k, m in ((k, _SOLID_ITEM.match(b)) for k, b in ents.items())
            if m is not None}
    solids = {k for k, v in kind.items() if v != b"SHELL_BASED_SURFACE_MODEL"} or set(kind)
    contexts = []
    for body in ents.values():
        m = _REPRESENTATION.match(body)
        if m is not None:   # (a *_RELATIONSHIP keyword does not end in REPRESENTATION)
            args = _arguments(body, m.group(1))
        else:   # a complex entity: the supertype's (name, items, context)
            args = (_arguments(body, b"REPRESENTATION") if body.lstrip().startswith(b"(")
                    else None)
        if not args or len(args) < 3:
            continue
        items = {int(x) for x in re.findall(rb"#(\d+)", args[1])}
        ctx = re.fullmatch(rb"#(\d+)", args[2])
        if ctx and items & solids:
            contexts.append(int(ctx.group(1)))
    names = []
    for c in dict.fromkeys(contexts):
        assigned = _arguments(ents.get(c, b""), b"GLOBAL_UNIT_ASSIGNED_CONTEXT")
        for ref in re.findall(rb"#(\d+)", assigned[0] if assigned else b""):
            name = _length_unit_name(ents.get(int(ref), b""))
            if name is not None and name not in names:
                names.append(name)
    return names


def _label_name(label) -> str:
    """The XCAF label's name, or "" where it has none.

    OCP's ``FindAttribute`` dereferences a null handle when the label has no such
    attribute (a segmentation fault, not False: an Autodesk Inventor 2020 file whose
    solids are sub-shapes of their part without names of their own), so it is asked only
    after ``IsAttribute`` says the name is there."""
    gid = TDataStd_Name.GetID_s()
    if label.IsNull() or not label.IsAttribute(gid):
        return ""
    attr = TDataStd_Name()
    if label.FindAttribute(gid, attr):
        return _one_line(attr.Get().ToExtString())
    return ""


@dataclass
class _SolidItem:
    name: str
    path: str
    shape: object  # TopoDS_Solid, location applied
    note: str = ""
    corners: np.ndarray = None   # (2, 3) its box, lo and hi (load_step)


#: An OCCT document's label entry ('=>[0:1:1:1]'), which FreeCAD's exporter writes as the
#: name of an assembly's instances: not a name.
_LABEL_ENTRY = re.compile(r"=>\[[0-9:]*\]")


#: The names OCCT's STEP reader gives the labels it makes for shapes the file leaves
#: unnamed: their shape type.  A Siemens NX part whose product also holds wireframe and
#: construction geometry is read as an assembly of 'SOLID' and 'COMPOUND' under the
#: product 'part_parametric'; the solid was named 'SOLID'.
_OCCT_PLACEHOLDERS = frozenset({"COMPOUND", "COMPSOLID", "SOLID", "SHELL", "FACE", "WIRE",
                                "EDGE", "VERTEX", "SHAPE"})


def _leaves(st, label, loc, prefix, out, instance="", placeholders=_OCCT_PLACEHOLDERS):
    """Walk an XCAF assembly: (path names, label, accumulated location) per simple shape.

    Each level is named by its instance (the STEP NEXT_ASSEMBLY_USAGE_OCCURRENCE's name,
    e.g. 'far' for the second use of a product 'near', 'Bolt<2>') where that is a name
    and not a bare number or an OCCT label entry ('=>[0:1:1:1]', as FreeCAD writes), else
    by its product.  A level below another whose only name is one of ``placeholders``
    (the shape type OCCT names an unnamed shape by, where the file has no such name) is
    not a level of its own: it takes its parent's name."""
    name = _label_name(label) or "unnamed"
    if instance and not instance.isdigit() and not _LABEL_ENTRY.fullmatch(instance):
        name = instance
    here = prefix + [name]
    if prefix and name in placeholders:
        here = prefix
    if st.IsAssembly_s(label):
        comps = TDF_LabelSequence()
        st.GetComponents_s(label, comps, False)
        for i in range(1, comps.Length() + 1):
            comp = comps.Value(i)
            ref = TDF_Label()
            if not st.GetReferredShape_s(comp, ref):
                continue
            _leaves(st, ref, loc.Multiplied(st.GetLocation_s(comp)), here, out,
                    _label_name(comp), placeholders)
    elif st.IsSimpleShape_s(label):
        out.append((here or [name], label, loc))


def _explore(shape, what, avoid=None):
    exp = TopExp_Explorer(shape, what) if avoid is None else TopExp_Explorer(shape, what, avoid)
    while exp.More():
        yield exp.Current()
        exp.Next()


def _shell_as_solid(shell):
    """A solid from a closed shell, oriented outward."""
    mk = BRepBuilderAPI_MakeSolid(TopoDS.Shell_s(shell))
    solid = mk.Solid()
    BRepLib.OrientClosedSolid_s(solid)
    return solid


def _count(shape, what) -> int:
    return sum(1 for _ in _explore(shape, what))


def collect_solids(st, roots, warnings, placeholders=_OCCT_PLACEHOLDERS):
    """Solids (with names and paths) of the XCAF free shapes ``roots``.

    Closed shells outside solids become solids (with a note); open shells, free faces and
    solids whose shell is open are skipped with a warning.  ``placeholders``: names
    taken for OCCT's own rather than the file's (:func:`_leaves`).
    """
    leaves = []
    for i in range(1, roots.Length() + 1):
        _leaves(st, roots.Value(i), TopLoc_Location(), [], leaves,
                placeholders=placeholders)
    items, seen_paths = [], {}
    for names, label, loc in leaves:
        proto = st.GetShape_s(label)
        base = "/".join(names)
        found = []
        for s in _explore(proto, TopAbs_SOLID):
            sub = TDF_Label()
            own = _label_name(sub) if st.FindSubShape(label, s, sub) else ""
            found.append((own or names[-1], s.Moved(loc), ""))
        for sh in _explore(proto, TopAbs_SHELL, TopAbs_SOLID):
            nf = _count(sh, TopAbs_FACE)
            if BRep_Tool.IsClosed_s(sh):
                found.append((names[-1], _shell_as_solid(sh).Moved(loc),
                              "closed shell treated as a solid"))
            elif nf == 0:
                warnings.append(f"{base}: skipped an empty shell (no face the reader could "
                                "make: the file's faces are missing or invalid)")
            else:
                warnings.append(f"{base}: skipped an open shell of {nf} face(s) "
                                "(free surfaces, not a solid)")
        free = _count_free_faces(proto)
        if free:
            warnings.append(f"{base}: skipped {free} free face(s) (free surfaces, not a solid)")
        for k, (name, solid, note) in enumerate(found):
            path = base if len(found) == 1 else f"{base}[{k}]"
            n = seen_paths.get(path, 0) + 1
            seen_paths[path] = n
            items.append(_SolidItem(name, path if n == 1 else f"{path}#{n}", solid, note))
    return items


def _count_free_faces(shape) -> int:
    return sum(1 for _ in _explore(shape, TopAbs_FACE, TopAbs_SHELL))


def _solid_is_closed(solid) -> bool:
    return all(BRep_Tool.IsClosed_s(sh) for sh in _explore(solid, TopAbs_SHELL))


def open_shell_reason(solid, scale=None) -> str:
    """Why the shell of ``solid`` bounds no volume, or ``''``: free edges (an edge on one
    face only), or a degenerate edge that is not a point (:func:`false_pole`; ``scale``
    the solid's diagonal, mm, measured here if not given)."""
    if not _solid_is_closed(solid):
        return "free edges"
    if scale is None:
        scale = length_scale(_bbox_corners([solid]))
    pole = false_pole(solid, scale)
    if pole is not None:
        return (f"an edge the file calls degenerate, a pole, of a {pole[1]} face is a "
                f"curve reaching {pole[0]:.3g} mm from its vertex")
    return ""


def _inside_out(solid) -> bool:
    """OCCT's standard test: the point at infinity classifies as IN."""
    cls = BRepClass3d_SolidClassifier(solid)
    cls.PerformInfinitePoint(0.0)
    return cls.State() == TopAbs_IN


#: Distinct lines of OCCT's console output kept as warnings (the rest are counted).
_OCCT_MESSAGES_KEPT = 5


@contextlib.contextmanager
def _occt_console(messages):
    """Capture what OCCT prints on the process's stdout (file descriptor 1) while the
    block runs, and append its distinct lines to ``messages``: OCCT's STEP reader reports
    a file's defects there (``*** ERR StepReaderData : Unresolved Reference ***``), where
    they would corrupt ``solidray massprops --json``."""
    sys.stdout.flush()
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        saved = os.dup(1)
        try:
            os.dup2(tmp.fileno(), 1)
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace")
    lines = []
    for line in text.splitlines():
        line = _one_line(re.sub(r"\x1b\[[0-9;]*m", "", line)).strip(" *")
        if line and line not in lines:
            lines.append(line)
    messages.extend(lines[:_OCCT_MESSAGES_KEPT])
    if len(lines) > _OCCT_MESSAGES_KEPT:
        messages.append(f"... and {len(lines) - _OCCT_MESSAGES_KEPT} more OCCT messages")


def read_step(path: str, messages=None):
    """OCCT reading of ``path`` into an XCAF document.

    ``messages`` (a list), if given, receives the lines OCCT prints while reading
    (:func:`_occt_console`); else they go to stdout as OCCT writes them.

    Returns
    -------
    (shape tool, free shape labels, file unit names as written (list of str), document)
    """
    if messages is not None:
        with _occt_console(messages):
            return read_step(path)
    doc = TDocStd_Document(TCollection_ExtendedString("XmlOcaf"))
    # the document works in mm: OCCT scales the file's unit to it on transfer
    XCAFDoc_DocumentTool.SetLengthUnit_s(doc, 1.0, UnitsMethods_LengthUnit_Millimeter)
    # The names of the solids themselves (a MANIFOLD_SOLID_BREP's 'Body1', where several
    # bodies share one product, as Fusion 360, Inventor and Shapr3D write them): OCCT's
    # reader keeps them only when told to, by a process-wide setting that a reader takes
    # when it is made; restored after
    # (and the names XCAF gives the labels of unnamed shapes, their type, which
    # _OCCT_PLACEHOLDERS recognizes, are also a process-wide switch: cadquery's assembly
    # export turns it off, after which an unnamed body was 'unnamed' instead of its
    # product's name; set for the read, restored after)
    STEPCAFControl_Controller.Init_s()
    key = "read.stepcaf.subshapes.name"
    keep = Interface_Static.IVal_s(key) if Interface_Static.IsPresent_s(key) else None
    auto = XCAFDoc_ShapeTool.AutoNaming_s()
    try:
        XCAFDoc_ShapeTool.SetAutoNaming_s(True)
        if keep is not None:
            Interface_Static.SetIVal_s(key, 1)
        reader = STEPCAFControl_Reader()
        reader.SetNameMode(True)
        reader.SetColorMode(False)
        reader.SetLayerMode(False)
        status = reader.ReadFile(path)
        if status != IFSelect_RetDone:
            raise CadImportError(f"{path}: OCCT cannot parse the STEP file ({status.name})")
        units = _file_unit(reader.Reader())
        done = reader.Transfer(doc)
    finally:
        XCAFDoc_ShapeTool.SetAutoNaming_s(auto)
        if keep is not None:
            Interface_Static.SetIVal_s(key, keep)
    if not done:
        raise CadImportError(f"{path}: OCCT could not transfer any shape from the file")
    st = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    roots = TDF_LabelSequence()
    st.GetFreeShapes(roots)
    return st, roots, units, doc


def _bbox_corners(shapes):
    box = Bnd_Box()
    for s in shapes:
        BRepBndLib.AddOptimal_s(s, box, False, False)
    if box.IsVoid():
        return np.zeros((1, 3))
    x0, y0, z0, x1, y1, z1 = box.Get()
    return np.array([[x0, y0, z0], [x1, y1, z1]])


def select_solids(names, wanted, paths) -> list:
    """Indices of the solids ``wanted`` names: None (all), an index, or a name or an
    assembly path (every solid that has it).  A ``ValueError`` says what is wrong."""
    if wanted is None:
        return list(range(len(names)))
    if isinstance(wanted, (bool, np.bool_)):
        raise ValueError(f"solid must be a name, an assembly path or an index, got {wanted!r}")
    if isinstance(wanted, (int, np.integer)):
        if not 0 <= wanted < len(names):
            raise ValueError(f"no solid {wanted}: the model has {len(names)}")
        return [int(wanted)]
    hit = [i for i, (n, p) in enumerate(zip(names, paths)) if wanted in (n, p)]
    if not hit:
        # what can be given: a name where it is one solid's, else each solid's path (as
        # the report labels them; a name many solids share would take them all)
        count = collections.Counter(names)
        labels = [p if count[n] > 1 and p else n for n, p in zip(names, paths)]
        shown = ", ".join(repr(x) for x in labels[:_SOLIDS_LISTED])
        more = (f" and {len(labels) - _SOLIDS_LISTED} more"
                if len(labels) > _SOLIDS_LISTED else "")
        raise ValueError(f"no solid named {wanted!r}; solids: {shown}{more}")
    return hit


#: Solids an error listing the file's solids names at most.
_SOLIDS_LISTED = 20


def load_step(path, tolerance=None, *, relative_tolerance=tolerances.FIT_TOLERANCE_REL,
              solid=None):
    """Read a STEP file into solids, faces, trim loops and bicubic patches (mm).

    Parameters
    ----------
    path : str or os.PathLike
    tolerance : float, optional
        Absolute fit tolerance in mm, for every solid.  Default: per solid,
        ``relative_tolerance`` times the solid's own bounding-box diagonal (mass
        properties are relative to each solid, so a 10 mm screw in a 5 m assembly is fitted
        to 1e-8 of 10 mm, not of 5 m).
    relative_tolerance : float
    solid : str or int, optional
        Fit only the solids this names (:func:`select_solids`: a name, an assembly path,
        or an index among the file's closed solids); the others are not converted (the
        model's ``length_scale`` is still the whole file's).  Default: every solid.

    Returns
    -------
    Model

    Raises
    ------
    CadImportError
        Missing, unreadable, non-STEP or truncated file, or no solid in it; the message is
        one line naming the file.  The file is only read, never written.
    """
    t_start = time.perf_counter()
    path = os.fspath(path)
    check_step_file(path)
    # What OCCT's reader gets wrong without a word, read from the file's text first
    with open(path, "rb") as fh:
        text = fh.read()
    ents = _entities(text) if (b"CONVERSION_BASED_UNIT" in text
                               or b"CARTESIAN_TRANSFORMATION_OPERATOR" in text) else {}
    nested = _nested_length_unit(ents)
    odd = _non_rigid_placement(ents)
    for found, what, why, remedy in (
            (nested, "its length unit {0!r} is defined through another conversion-based "
             "unit ({1!r})", "it reads such a file at the wrong scale",
             "define {0!r} in SI units"),
            (odd, "its CARTESIAN_TRANSFORMATION_OPERATOR_3D #{0} {1}",
             "it reads such a placement as a rotation",
             "export the placed part as geometry instead")):
        if found is not None:
            raise CadImportError(f"{path}: {what.format(*found)}, which OCCT's reader does "
                                 f"not apply ({why}); {remedy.format(*found)}")
    warnings = []
    try:
        occt = []
        st, roots, units, _doc = read_step(path, occt)
        warnings += [f"OCCT's reader: {m}" for m in occt]
        # (a shape type the file itself writes as a name, 'SOLID', is a name)
        items = collect_solids(st, roots, warnings, frozenset(
            n for n in _OCCT_PLACEHOLDERS if f"'{n}'".encode() not in text))
    except CadImportError:
        raise
    except Exception as exc:  # OCCT failures must not leak as other exception types
        raise CadImportError(f"{path}: OCCT failed while reading "
                             f"({type(exc).__name__}: {_one_line(exc)})") from None
    if text.count(b"GLOBAL_UNIT_ASSIGNED_CONTEXT") > 1:
        # Several contexts: the solids' own (an assembly's may be another)
        if not ents:
            ents = _entities(text)
        units = _solid_length_units(ents) or units
    units, unit_notes = _unit_labels(units, _length_unit_factors(ents))
    warnings += unit_notes
    file_unit = ", ".join(units) if units else "unknown"
    if len(units) > 1:
        warnings.append(f"the solids are in several length units ({file_unit}); all "
                        f"converted to mm")
    good = []
    for it in items:
        # (each solid's optimal box once: up to 75 ms on a B-spline body, and the model's
        # scale, each solid's own and the false-pole test all need it)
        it.corners = _bbox_corners([it.shape])
        why = open_shell_reason(it.shape, length_scale(it.corners))
        if why:
            warnings.append(f"{it.path}: skipped a solid whose shell is open ({why})")
        else:
            good.append(it)
    if not good:
        what = "; ".join(warnings) if warnings else "the file holds no shape"
        raise CadImportError(f"{path}: no closed solid in the file ({_one_line(what)})")

    scale = length_scale(np.vstack([it.corners for it in good]))
    all_names = [it.name for it in good]
    chosen = [good[i] for i in select_solids(all_names, solid, [it.path for it in good])]
    rel = None if tolerance is not None else float(relative_tolerance)
    t = float(tolerance) if tolerance is not None else rel * scale
    if not (t > 0.0 and math.isfinite(t)):
        raise CadImportError(f"{path}: fit tolerance must be positive, got {t}")
    return _fit_solids(path, chosen, tolerance, rel, warnings, t_start, file_unit, scale,
                       all_names, solid)


def _fit_solids(path, chosen, tolerance, rel, warnings, t_start, file_unit, scale,
                all_names, solid):
    """The :class:`Model` of the solid items ``chosen`` (:class:`_SolidItem`, with their
    boxes), each fitted to ``tolerance`` mm or, where None, to ``rel`` of its own
    diagonal; ``warnings`` (a list, extended) and the rest are the model's
    (:func:`load_step`, :meth:`Model.refit`)."""
    solids, faces, sets, occt_faces, occt_solids = [], [], [], [], []
    for it in chosen:
        # Compute this solid's fit tolerance: relative to its own size
        own_scale = length_scale(it.corners)
        tol = float(tolerance) if tolerance is not None else rel * own_scale
        try:
            conv = _convert_solid(it, tol)
        except Exception as exc:
            warnings.append(f"{it.path}: skipped, a face failed to convert "
                            f"({type(exc).__name__}: {_one_line(exc)})")
            continue
        s_index = len(solids)
        first = len(faces)
        if conv["inverted"]:
            it.note = "; ".join(n for n in (it.note, "inside-out solid: orientation reversed")
                                if n)
        start = sum(len(p) for p in sets)
        gaps = 0.0
        loop_gaps = []
        for k, (fd, face, sign) in enumerate(conv["faces"]):
            cp, ug, vg = fd["cp"], fd["ug"], fd["vg"]
            nu, nv = cp.shape[:2]
            n = nu * nv
            pm = np.empty((nu, nv, 4))
            pm[:, :, 0] = ug[:-1, None]
            pm[:, :, 1] = ug[1:, None]
            pm[:, :, 2] = vg[None, :-1]
            pm[:, :, 3] = vg[None, 1:]
            pm = pm.reshape(n, 4)
            cpf = cp.reshape(n, 4, 4, 3)
            f_index = first + k
            sets.append(PatchSet(cpf, np.full(n, s_index), np.full(n, f_index),
                                 np.full(n, sign, np.int8), pm))
            faces.append(Face(f_index, s_index, fd["surface_type"], fd["reversed"],
                              fd["bounds"], fd["loops"], fd["fit_error"], fd["exact"],
                              slice(start, start + n), (nu, nv), net_uv_scale(cpf, pm),
                              fd["edge_gap"], fd["loop_gap"]))
            occt_faces.append(face)
            start += n
            if not fd["converged"]:
                warnings.append(f"{it.path}: face {f_index} ({fd['surface_type']}) reached "
                                f"fit error {fd['fit_error']:.3g} mm > target "
                                f"{tolerances.FIT_TARGET_FRACTION * tol:.3g} mm with "
                                f"{n} patches (a finer grid would pass the limit of "
                                f"{MAX_PATCHES_PER_FACE} per face, or of "
                                f"{MAX_FIT_ROUNDS} refinements)")
            if fd["loop_gap"] > tol:
                loop_gaps.append((f_index, fd["loop_gap"]))
            gaps = max(gaps, fd["edge_gap"])
        if loop_gaps:
            # (one line per solid: a chamfered polygon can have one at every face)
            ids = ", ".join(str(f) for f, _ in loop_gaps[:8])
            more = f" and {len(loop_gaps) - 8} more" if len(loop_gaps) > 8 else ""
            word = "face" if len(loop_gaps) == 1 else "faces"
            warnings.append(f"{it.path}: trim loops with gaps between edges, up to "
                            f"{max(g for _, g in loop_gaps):.3g} mm, at {word} {ids}{more}")
        if gaps > tol:
            # (once per solid: a sewn model has such gaps at many faces)
            warnings.append(f"{it.path}: its faces lie up to {gaps:.3g} mm off their shared "
                            f"edges (within the CAD model's edge tolerances; the mass "
                            f"properties' 'gaps' error term charges it)")
        solids.append(Solid(s_index, it.name, it.path, it.note,
                            np.arange(first, len(faces)), tol, own_scale))
        occt_solids.append(it.shape)
    if not solids:
        raise CadImportError(f"{path}: no solid could be converted "
                             f"({_one_line('; '.join(warnings))})")
    return Model(path=path, file_unit=file_unit, unit="mm",
                 tolerance=max(s.tolerance for s in solids), solids=solids, faces=faces,
                 patches=PatchSet.concatenate(sets), warnings=warnings,
                 seconds=time.perf_counter() - t_start, length_scale=scale,
                 relative_tolerance=rel, _occt_faces=occt_faces, _occt_solids=occt_solids,
                 selection=solid, all_solid_names=all_names)


def _convert_solid(item, tol):
    """Faces of one solid as (face data, OCCT face, patch sign).

    A solid that is inside out (OCCT's infinite-point test says IN) is reversed first,
    so that every face's orientation, and with it the patch sign, points out of the
    material; ``item.shape`` is replaced by the reversed solid.
    """
    solid = item.shape
    inverted = _inside_out(solid)
    if inverted:
        solid = TopoDS.Solid_s(solid.Reversed())
        item.shape = solid
    out = []
    for f in _explore(solid, TopAbs_FACE):
        face = TopoDS.Face_s(f)
        ori = face.Orientation()
        if ori not in (TopAbs_FORWARD, TopAbs_REVERSED):
            continue  # INTERNAL / EXTERNAL faces bound no volume
        fd = face_patches(face, tol)
        fd["reversed"] = ori == TopAbs_REVERSED
        out.append((fd, face, -1 if fd["reversed"] else 1))
    if not out:
        raise ValueError("solid without faces")
    return {"faces": out, "inverted": inverted}


# --------------------------------------------------------------------------------------
# OCCT's own mass properties and tessellation: the references and the peer method that
# solidray.massprops compares against (OCP stays in this module).
# --------------------------------------------------------------------------------------

def _freeform(solid) -> bool:
    """Whether OCCT's plain Gauss integration is not exact on ``solid``: a face that is not
    a plane, quadric or torus, or an edge that is not a line, circle or ellipse (a B-spline
    intersection curve of two cylinders: on a cylinder with a cross hole the plain variant
    is 2.9e-5 off the closed form in volume, the adaptive one 1e-12)."""
    from OCP.GeomAbs import GeomAbs_Circle, GeomAbs_Cone, GeomAbs_Cylinder, \
        GeomAbs_Ellipse, GeomAbs_Line, GeomAbs_Plane, GeomAbs_Sphere, GeomAbs_Torus
    analytic = {GeomAbs_Plane, GeomAbs_Cylinder, GeomAbs_Cone, GeomAbs_Sphere, GeomAbs_Torus}
    conics = {GeomAbs_Line, GeomAbs_Circle, GeomAbs_Ellipse}
    for f in _explore(solid, TopAbs_FACE):
        if BRepAdaptor_Surface(TopoDS.Face_s(f)).GetType() not in analytic:
            return True
    for e in _explore(solid, TopAbs_EDGE):
        e = TopoDS.Edge_s(e)
        if not BRep_Tool.Degenerated_s(e) and BRepAdaptor_Curve(e).GetType() not in conics:
            return True
    return False


def occt_mass_properties(model: "Model", index: int, eps: float = 1e-12) -> dict:
    """OCCT's volume, centre of mass and inertia (about the centre of mass, global axes,
    OCCT's sign convention) of solid ``index`` of a model from :func:`load_step`.

    ``BRepGProp.VolumeProperties_s`` on the solid moved to its box centre (so a part far
    from the origin loses no digits), the adaptive ``Eps`` variant where a face is
    freeform or an edge is not a conic (:func:`_freeform`), the plain Gauss one where all
    faces are planes, quadrics or tori bounded by lines, circles and ellipses (exact for
    them), as ``models/make_models.py`` computes ``reference.json``.

    OCCT's integrators are not always right on freeform faces: on models/ the adaptive
    variant breaks the rotational symmetry of surfaces of revolution (the vase: Ixx - Iyy =
    2.7e-4 Ixx) and is off by 3.4e-5 of the inertia on the loft's B-spline, where the plain
    variant is off by 3.7e-4 in the volume.  So for a freeform solid the plain variant
    runs too, and ``spread`` says how far the two differ (volume / V, centre / box
    diagonal, inertia Frobenius / largest principal moment): the reference is not known
    better than that.

    Returns
    -------
    dict: volume, center_of_mass (3,), inertia (3, 3), method, seconds (of the integrator
    whose values these are), spread (dict of the three relative differences).
    """
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Transform
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps
    from OCP.gp import gp_Trsf
    t0 = time.perf_counter()
    solid = model.occt_solid(index)
    box = Bnd_Box()
    BRepBndLib.Add_s(solid, box)
    x0, y0, z0, x1, y1, z1 = box.Get()
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2])
    shift = gp_Trsf()
    shift.SetTranslation(gp_Vec(-c[0], -c[1], -c[2]))
    moved = BRepBuilderAPI_Transform(solid, shift, True).Shape()
    def values(props):
        m = props.MatrixOfInertia()
        return (props.Mass(), np.array(props.CentreOfMass().Coord()) + c,
                np.array([[m.Value(i, j) for j in (1, 2, 3)] for i in (1, 2, 3)]))

    t_setup = time.perf_counter() - t0
    t1 = time.perf_counter()
    plain = GProp_GProps()
    BRepGProp.VolumeProperties_s(moved, plain, True)
    t_plain = time.perf_counter() - t1
    t1 = time.perf_counter()
    adaptive = GProp_GProps()
    BRepGProp.VolumeProperties_s(moved, adaptive, eps, True)
    t_adaptive = time.perf_counter() - t1
    # The reference: the adaptive variant for a freeform solid, the plain one otherwise;
    # the spread between the two always
    if _freeform(solid):
        (V, com, inertia), (Vo, co, Io) = values(adaptive), values(plain)
        seconds = t_setup + t_adaptive
        method = (f"BRepGProp.VolumeProperties_s(Eps={eps:g}, OnlyClosed=True); spread "
                  "against the plain Gauss variant")
    else:
        (V, com, inertia), (Vo, co, Io) = values(plain), values(adaptive)
        seconds = t_setup + t_plain
        method = (f"BRepGProp.VolumeProperties_s(OnlyClosed=True) (Gauss); spread against "
                  f"the Eps={eps:g} variant")
    lmax = max(float(np.max(np.abs(np.linalg.eigvalsh(inertia)))), np.finfo(float).tiny)
    spread = {"volume": abs(V - Vo) / max(abs(V), np.finfo(float).tiny),
              "center_of_mass": float(np.linalg.norm(com - co)) / model.length_scale,
              "inertia": float(np.linalg.norm(inertia - Io)) / lmax}
    return {"volume": V, "center_of_mass": com, "inertia": inertia, "method": method,
            "seconds": seconds, "spread": spread}


def occt_tessellation(model: "Model", index: int, tolerance: float, angular: float = 0.5):
    """Triangles of solid ``index`` by OCCT's mesher (what cadquery's tessellate does).

    Parameters
    ----------
    tolerance : float
        Linear deflection (mm).
    angular : float
        Angular deflection (radians).

    Returns
    -------
    vertices : (n, 3) float
    triangles : (m, 3) int
        Oriented outward (REVERSED faces flipped).
    """
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepTools import BRepTools as _BT
    solid = model.occt_solid(index)
    _BT.Clean_s(solid)
    BRepMesh_IncrementalMesh(solid, float(tolerance), False, float(angular), True)
    verts, tris = [], []
    offset = 0
    for f in _explore(solid, TopAbs_FACE):
        face = TopoDS.Face_s(f)
        loc = TopLoc_Location()
        tri = BRep_Tool.Triangulation_s(face, loc)
        if tri is None:
            continue
        trsf = loc.Transformation()
        nv = tri.NbNodes()
        pts = np.empty((nv, 3))
        for i in range(nv):
            p = tri.Node(i + 1).Transformed(trsf)
            pts[i] = (p.X(), p.Y(), p.Z())
        nt = tri.NbTriangles()
        t = np.empty((nt, 3), np.int64)
        for i in range(nt):
            t[i] = tri.Triangle(i + 1).Get()
        t -= 1
        if face.Orientation() == TopAbs_REVERSED:
            t = t[:, ::-1]
        verts.append(pts)
        tris.append(t + offset)
        offset += nv
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(verts), np.concatenate(tris)
