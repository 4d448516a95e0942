"""The scene of the paper's Images section: one bicubic patch with a ridge, 400 x 400 view.

The paper does not give its patch's control points or camera.  This is a patch with the
features its text describes: a ridge whose silhouette edge meets the straight edge of the
patch in the foreground, seen in perspective through a window that the patch essentially
spans, so that about 2**-8.5 of the patch's side projects to one pixel.  It is the workload
of ``solidray render-patch`` and of the chip model's measured ratios.

The window is fitted to the patch rather than given as a field of view: the pinhole camera
looks from :data:`EYE` at the centre of the patch, and its square window is the smallest
one, centred on the patch's projection, that contains the projection of a dense grid of
surface points (an off-axis frustum, still a plain perspective view).  The longer side of
the patch's projection is then the window's side, 400 pixels.
"""
from __future__ import annotations

import numpy as np

from .bezier import grid_points

#: Image size of the paper's figures.
IMAGE_SIZE = 400

#: Camera position: beside the ridge (+x), a little in front (-y) and below the crest's
#: far end, so the crest is a silhouette against the background that runs down to the
#: straight front edge (v = 0), and the straight side edge (u = 1) is in the foreground.
EYE = (2.5, -0.4, 0.75)

#: Surface samples per parameter direction for fitting the window.  The projection of the
#: patch between samples can lie outside the samples' hull by about the chord error,
#: (curvature x h**2 / 8) with h = 1/128: far below a pixel at 400 x 400.
FIT_SAMPLES = 129


def ridge_patch() -> np.ndarray:
    """(4, 4, 3) float: a 1 x 1 patch in x, y with a ridge along y, its crest near x = 1/2.

    Across the ridge (u, along x) the height's control values are 0, h, h, 0; along it
    (v, along y) the ridge grows from nothing at the front edge v = 0 to its full height
    and falls a little towards the back.  The middle rows lean in x by different amounts
    per v, so the crest wanders and the surface is genuinely bicubic (not a ruled or
    translational surface).  The edges u = 0, u = 1 (z = 0) and v = 0 (z = 0) are straight
    lines; v = 1 is an arch.
    """
    g = np.linspace(0.0, 1.0, 4)
    height = np.array([0.0, 0.8, 0.8, 0.0])        # across the ridge (u)
    growth = np.array([0.0, 1.2, 1.3, 1.0])        # along the ridge (v): flat at the front
    lean = np.array([0.0, 0.15, -0.1, 0.05])       # of the middle rows, along the ridge (v)
    P = np.zeros((4, 4, 3))
    for i in range(4):
        for j in range(4):
            P[i, j] = [g[i] + lean[j] * (i in (1, 2)), g[j], height[i] * growth[j]]
    return P


def camera(patch=None, eye=EYE):
    """Pinhole camera at ``eye`` whose square window the patch just spans.

    Parameters
    ----------
    patch : (4, 4, 3) or (P, 4, 4, 3) float, optional
        One patch or a patch set; default :func:`ridge_patch`.
    eye : (3,) float
        Camera position; it must see every patch wholly in front of it.

    Returns
    -------
    eye : (3,) float
    axes : (3, 3) float
        Rows: right, up and forward unit vectors (forward looks at the patch's centre).
    centre : (2,) float
        Window centre on the image plane at unit distance, in (right, up) coordinates.
    half : float
        Half the window's side on that plane.

    Raises
    ------
    ValueError
        The patch is not entirely in front of the camera, or ``eye`` is not a 3-vector.
    """
    P = ridge_patch() if patch is None else np.asarray(patch, dtype=np.float64)
    P = P.reshape(-1, 4, 4, 3)
    e = np.asarray(eye, dtype=np.float64)
    if e.shape != (3,) or not np.all(np.isfinite(e)):
        raise ValueError(f"eye must be a finite 3-vector, got {eye!r}")
    s = np.linspace(0.0, 1.0, FIT_SAMPLES)
    pts = grid_points(P, s, s).reshape(-1, 3)
    fwd = pts.mean(axis=0) - e
    dist = np.linalg.norm(fwd)
    if not (np.isfinite(dist) and dist > 0.0):
        raise ValueError("the eye must be away from the patches' centre (and the patches' "
                         "coordinates finite)")
    fwd /= dist
    # (z up, unless the camera looks along z: then y up)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    rel = pts - e
    depth = rel @ fwd
    if np.any(depth <= 0.0):
        raise ValueError("the patch must lie entirely in front of the camera")
    x = (rel @ right) / depth
    y = (rel @ up) / depth
    centre = np.array([x.max() + x.min(), y.max() + y.min()]) / 2.0
    half = max(x.max() - x.min(), y.max() - y.min()) / 2.0
    return e, np.stack([right, up, fwd]), centre, float(half)


def view_rays(size: int = IMAGE_SIZE, patch=None, eye=EYE):
    """Primary rays through the pixel centres of the fitted window, row-major from the top.

    Parameters
    ----------
    size : int
        Image width and height in pixels.
    patch : (4, 4, 3) or (P, 4, 4, 3) float, optional
        The patch or patch set the window is fitted to (default :func:`ridge_patch`).
    eye : (3,) float
        Camera position.

    Returns
    -------
    origins : (size * size, 3) float
    directions : (size * size, 3) float
        Unit directions; ray ``r`` is pixel (row ``r // size``, column ``r % size``).
    """
    if not isinstance(size, (int, np.integer)) or isinstance(size, bool) or size < 1:
        raise ValueError(f"size must be a positive integer, got {size!r}")
    e, (right, up, fwd), centre, half = camera(patch, eye)
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    xx, yy = np.meshgrid(centre[0] + c * half, centre[1] - c * half)
    d = fwd[None, :] + xx.reshape(-1, 1) * right[None, :] + yy.reshape(-1, 1) * up[None, :]
    d /= np.linalg.norm(d, axis=1)[:, None]
    return np.tile(e, (size * size, 1)), d
