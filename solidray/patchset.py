"""The patch set: control points plus the per-patch bookkeeping that solids need.

A :class:`PatchSet` is what every stage after import works on: the kernel only sees the
control points, grouping needs to know which solid and face a patch belongs to and which
way its outward normal points, and trimming needs the map from the patch's own (s, t) in
[0, 1]^2 to its face's (u, v).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from . import tolerances


def coordinate_extremes(cp):
    """``(largest |coordinate|, smallest non-zero patch extent)`` of (P, 4, 4, 3) control
    points (the extent: the largest side of a patch's control-point box; inf if none).
    (Over a (P, 3, 16) copy: numpy reduces the middle axes of (P, 16, 3) ~2x slower, 34
    against 17 ms for 27k patches.)"""
    if cp.shape[0] == 0:
        return 0.0, math.inf
    per = np.ascontiguousarray(cp.reshape(cp.shape[0], 16, 3).transpose(0, 2, 1))
    ext = (per.max(axis=2) - per.min(axis=2)).max(axis=1)
    ext = ext[ext > 0.0]
    return float(np.abs(per).max()), (float(ext.min()) if ext.size else math.inf)


@dataclass(frozen=True)
class PatchSet:
    """Bicubic Bezier patches of one or more solids.

    Attributes
    ----------
    control_points : (P, 4, 4, 3) float
        Control points ``[i_u, j_v, xyz]``; the patch is
        ``S(s, t) = sum_ij B_i(s) B_j(t) control_points[i, j]``.
    solid : (P,) int
        Index of the solid the patch bounds.
    face : (P,) int
        Index of the (trimmed) face the patch belongs to; ``-1`` for an untrimmed patch
        that is a face of its own.
    sign : (P,) int8
        +1 when the outward normal of the solid is ``dS/ds x dS/dt``, -1 when it is the
        opposite (a REVERSED face, or a patch wound the other way).
    param_map : (P, 4) float
        ``(u0, u1, v0, v1)``: the face parameter of patch point (s, t) is
        ``(u0 + s (u1 - u0), v0 + t (v1 - v0))``.
    """

    control_points: np.ndarray
    solid: np.ndarray
    face: np.ndarray
    sign: np.ndarray
    param_map: np.ndarray

    def __post_init__(self):
        cp = np.ascontiguousarray(self.control_points, dtype=np.float64)
        if cp.ndim != 4 or cp.shape[1:] != (4, 4, 3):
            raise ValueError(f"control points must have shape (P, 4, 4, 3), got {cp.shape}")
        p = cp.shape[0]
        object.__setattr__(self, "control_points", cp)
        for name, dtype, shape in (
            ("solid", np.int64, (p,)),
            ("face", np.int64, (p,)),
            ("sign", np.int8, (p,)),
            ("param_map", np.float64, (p, 4)),
        ):
            arr = np.ascontiguousarray(getattr(self, name), dtype=dtype)
            if arr.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)
        if not np.all(np.isfinite(cp)):
            raise ValueError("control points contain NaN or inf")
        if np.any((self.sign != 1) & (self.sign != -1)):
            raise ValueError("sign must be +1 or -1")

    def __len__(self) -> int:
        return self.control_points.shape[0]

    @property
    def n_solids(self) -> int:
        return int(self.solid.max()) + 1 if len(self) else 0

    @cached_property
    def length_scale(self) -> float:
        """:func:`solidray.tolerances.length_scale` of the control points, computed once.

        The arrays of a PatchSet are not to be changed after it is made (it is frozen), so
        the value stays valid; every cast of a mass-property run asks for it.
        """
        return tolerances.length_scale(self.control_points)

    @cached_property
    def magnitude(self) -> np.ndarray:
        """(P,) float: each patch's largest |control-point coordinate|, computed once (the
        size of the round-off in evaluating it, :data:`solidray.tolerances.NEWTON_ROUNDOFF`)."""
        n = len(self)
        if n == 0:
            return np.zeros(0)
        return np.abs(self.control_points.reshape(n, 48)).max(axis=1)

    @cached_property
    def coordinate_range(self):
        """``(largest |coordinate|, smallest non-zero patch extent)`` of the control points
        (the extent: the largest side of a patch's control-point box; ``inf`` when every
        patch is a point), computed once, for :func:`solidray.allhits.check_range`."""
        return coordinate_extremes(self.control_points)

    @cached_property
    def boxes(self):
        """``(size (P,), lo (S, 3), hi (S, 3))``: each patch's control-point box diagonal
        and each solid's control-point box (:func:`solidray.grouping._patch_boxes`),
        computed once: every cast asks for them (13k patches of a sphere take ~0.5 ms,
        twice in each of over a hundred casts of a mass-property run)."""
        from .grouping import _patch_boxes
        return _patch_boxes(self.control_points, self.solid, self.n_solids)

    @classmethod
    def from_patches(cls, patches, solid=None, sign=None) -> "PatchSet":
        """Untrimmed patches, each its own face, identity parameter map.

        Parameters
        ----------
        patches : (P, 4, 4, 3) float
        solid : (P,) int, optional
            Solid index per patch (default: all in solid 0).
        sign : (P,) int, optional
            Orientation per patch (default: +1, outward = dS/ds x dS/dt).
        """
        cp = np.asarray(patches, dtype=np.float64)
        if cp.ndim != 4 or cp.shape[1:] != (4, 4, 3):
            raise ValueError(f"patches must have shape (P, 4, 4, 3), got {cp.shape}")
        p = cp.shape[0]
        return cls(
            control_points=cp,
            solid=np.zeros(p, np.int64) if solid is None else solid,
            face=np.full(p, -1, np.int64),
            sign=np.ones(p, np.int8) if sign is None else sign,
            param_map=np.tile(np.array([0.0, 1.0, 0.0, 1.0]), (p, 1)),
        )

    def subset(self, mask) -> "PatchSet":
        """The patches where ``mask`` is true (a bool mask or an index array)."""
        return PatchSet(self.control_points[mask], self.solid[mask], self.face[mask],
                        self.sign[mask], self.param_map[mask])

    @staticmethod
    def concatenate(sets) -> "PatchSet":
        sets = list(sets)
        return PatchSet(*(np.concatenate([getattr(s, f) for s in sets])
                          for f in ("control_points", "solid", "face", "sign", "param_map")))
