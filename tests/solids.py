"""Closed patch solids for the tests, built here, independent of solidray."""
from __future__ import annotations

import numpy as np

from reference import flat_patch

# Unit cube faces as (corner, du, dv) with du x dv outward
_CUBE_FACES = [
    ([0, 0, 0], [0, 1, 0], [1, 0, 0]),   # z = 0, -z
    ([0, 0, 1], [1, 0, 0], [0, 1, 0]),   # z = 1, +z
    ([0, 0, 0], [1, 0, 0], [0, 0, 1]),   # y = 0, -y
    ([0, 1, 0], [0, 0, 1], [1, 0, 0]),   # y = 1, +y
    ([0, 0, 0], [0, 0, 1], [0, 1, 0]),   # x = 0, -x
    ([1, 0, 0], [0, 1, 0], [0, 0, 1]),   # x = 1, +x
]


def cube(lo=(0, 0, 0), size=1.0):
    """(6, 4, 4, 3): a box of 6 flat patches, outward dS/du x dS/dv."""
    lo = np.asarray(lo, float)
    return np.array([flat_patch(lo + size * np.asarray(c, float), size * np.asarray(a, float),
                                size * np.asarray(b, float)) for c, a, b in _CUBE_FACES])


def tetrahedron(A, B, C, D):
    """(4, 4, 4, 3): each triangle a patch with its edge u = 0 collapsed onto a vertex,
    wound outward."""
    V = [np.asarray(x, float) for x in (A, B, C, D)]
    cen = sum(V) / 4
    out = []
    for i, j, k in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
        p, q, r = V[i], V[j], V[k]
        if np.dot(np.cross(q - p, r - p), p - cen) < 0:
            q, r = r, q
        a = np.arange(4)[:, None, None] / 3.0
        b = np.arange(4)[None, :, None] / 3.0
        out.append((1 - a) * p + a * ((1 - b) * q + b * r))
    return np.stack(out)


def bulged_cube(bulge=0.25):
    """(6, 4, 4, 3): the unit cube with each face's four inner control points pushed out.

    The face boundaries stay the cube's straight edges, with the same points on both faces
    of an edge, so the solid is watertight.  Volume: 1 + 6 * bulge * (4/9)^2 ... see
    :func:`bulged_cube_volume`.
    """
    P = cube()
    for k, (c, a, b) in enumerate(_CUBE_FACES):
        n = np.cross(a, b).astype(float)
        P[k, 1:3, 1:3] += bulge * n
    # make shared edge points bitwise equal: snap every boundary point to its exact value
    for k in range(6):
        for i in range(4):
            for j in range(4):
                if i in (0, 3) or j in (0, 3):
                    P[k, i, j] = np.round(P[k, i, j] * 3.0) / 3.0
    return P


def bulged_cube_volume(bulge=0.25):
    """Exact volume: the cube plus 6 bumps, each the integral of the bulge height over the face.

    The height of face patch (s, t) along its normal is bulge * b(s) b(t) with
    b = B1 + B2 = 3 s (1 - s); its integral over [0, 1]^2 is bulge * (1/2)^2.
    """
    return 1.0 + 6.0 * bulge * 0.25


def torus(R=2.0, r=0.75, nu=12, nv=8, center=(0.0, 0.0, 0.0)):
    """Bicubic Hermite patches of a torus: a closed, watertight net of nu x nv patches.

    Shared edges are computed from the same corner data, bit for bit, and the seams use
    parameter index k mod n, so no crack is left.
    """
    c = np.asarray(center, float)

    def S(k, l):
        a = 2 * np.pi * (k % nu) / nu
        b = 2 * np.pi * (l % nv) / nv
        ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
        p = np.array([(R + r * cb) * ca, (R + r * cb) * sa, r * sb]) + c
        Sa = np.array([-(R + r * cb) * sa, (R + r * cb) * ca, 0.0])
        Sb = np.array([-r * sb * ca, -r * sb * sa, r * cb])
        Sab = np.array([r * sb * sa, -r * sb * ca, 0.0])
        return p, Sa, Sb, Sab

    da = 2 * np.pi / nu
    db = 2 * np.pi / nv
    out = []
    for k in range(nu):
        for l in range(nv):
            P = np.zeros((4, 4, 3))
            for ci, kk in ((0, k), (3, k + 1)):
                for cj, ll in ((0, l), (3, l + 1)):
                    p, Sa, Sb, Sab = S(kk, ll)
                    su = 1.0 if ci == 0 else -1.0
                    sv = 1.0 if cj == 0 else -1.0
                    ni = ci + (1 if ci == 0 else -1)
                    nj = cj + (1 if cj == 0 else -1)
                    P[ci, cj] = p
                    P[ni, cj] = p + su * Sa * da / 3
                    P[ci, nj] = p + sv * Sb * db / 3
                    P[ni, nj] = p + su * Sa * da / 3 + sv * Sb * db / 3 + su * sv * Sab * da * db / 9
            out.append(P)
    return np.array(out)


def flip(P):
    """Reverse the orientation of patches (swap u and v)."""
    return np.swapaxes(P, 1, 2).copy()


def divergence_volume(P, n=8):
    """Volume enclosed by closed outward patches, by the divergence theorem, Gauss-Legendre.

    V = 1/3 sum over patches of the integral of S . (S_u x S_v) du dv; exact for bicubic
    patches with n >= 8 points (the integrand has degree <= 11 in each variable).
    """
    x, w = np.polynomial.legendre.leggauss(n)
    x = 0.5 * (x + 1)
    w = 0.5 * w
    k = np.arange(4)
    binom = np.array([1, 3, 3, 1.0])
    B = binom * x[:, None] ** k * (1 - x[:, None]) ** (3 - k)
    b2 = np.stack([(1 - x) ** 2, 2 * x * (1 - x), x ** 2], axis=1)
    dB = np.zeros_like(B)
    dB[:, 0] = -3 * b2[:, 0]
    dB[:, 1] = 3 * (b2[:, 0] - b2[:, 1])
    dB[:, 2] = 3 * (b2[:, 1] - b2[:, 2])
    dB[:, 3] = 3 * b2[:, 2]
    S = np.einsum("ai,bj,pijc->pabc", B, B, P)
    Su = np.einsum("ai,bj,pijc->pabc", dB, B, P)
    Sv = np.einsum("ai,bj,pijc->pabc", B, dB, P)
    f = np.einsum("pabc,pabc->pab", S, np.cross(Su, Sv))
    return float(np.einsum("a,b,pab->", w, w, f) / 3.0)


def write_far_pair(path, distance=5000.0):
    """A STEP assembly 'pair' of one product, a 10 mm cylinder (r 5, h 10), placed twice:
    as 'near' at the origin and as 'far' ``distance`` along x; written with cadquery."""
    import cadquery as cq
    cyl = cq.Solid.makeCylinder(5, 10)
    assy = (cq.Assembly(name="pair").add(cyl, name="near")
            .add(cyl, name="far", loc=cq.Location(cq.Vector(distance, 0, 0))))
    assy.export(str(path))
    return path
