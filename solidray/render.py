"""The paper's Images section: one bicubic patch drawn at several maximum subdivision levels.

``solidray render-patch`` draws the ridge patch of :mod:`solidray.paper_scene` in its
400 x 400 perspective view, once per maximum subdivision level.  Each pixel's ray goes
through the software chip in nearest mode with no accuracy requirement, so the maximum
level alone ends the subdivision (the paper: "the accuracy requirement is set so that the
maximum subdivision level terminates the subdivision process").  The pixel's intensity is
linear in ``|N . ray|``, N the normal of the nearest result subpatch from its corner
control points (the paper's Extensions section), written as 8-bit grey: 255 where the
surface faces the ray, 0 where it is seen edge-on and for rays that miss.

At 3 levels the result boxes, each several dozen pixels across, are plain to see; at 7
they are still a few pixels across, so the shading bands; from 9 on, a result is about a
pixel (2**-9 of the patch, the patch spanning 400 pixels) and only aliasing remains.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from PIL import Image

from .allhits import all_hits
from .kernel import KernelConfig
from .paper_scene import IMAGE_SIZE, ridge_patch, view_rays

#: The maximum subdivision levels drawn by default (the paper's Fig. 5 to 10 range).
DEFAULT_LEVELS = (3, 5, 7, 9, 12)
#: Bits per component of the software chip that draws the images (the paper's Example II).
RENDER_BITS = 24
#: Largest image side accepted.
MAX_SIZE = 4000


def check_levels(levels, bits: int = RENDER_BITS) -> list[int]:
    """Validate maximum subdivision levels: integers from 1 to 2 L (the kernel's range),
    each once (a repeated level would draw and write the same image again)."""
    out = []
    for lv in levels:
        if not isinstance(lv, (int, np.integer)) or isinstance(lv, bool) or not 1 <= lv <= 2 * bits:
            raise ValueError(f"levels must be integers from 1 to {2 * bits}, got {lv!r}")
        if int(lv) not in out:
            out.append(int(lv))
    if not out:
        raise ValueError("give at least one level")
    return out


def shade(normals, directions) -> np.ndarray:
    """(n,) uint8: 8-bit intensity ``round(255 |N . d|)`` of unit normals and directions ((n, 3))."""
    dot = np.abs(np.einsum("ij,ij->i", normals, directions))
    return np.rint(255.0 * np.minimum(dot, 1.0)).astype(np.uint8)


def render_level(level: int, size: int = IMAGE_SIZE, patch=None) -> np.ndarray:
    """(size, size) uint8: the patch drawn with maximum subdivision level ``level``.

    Parameters
    ----------
    level : int
        D, the maximum subdivision level; no accuracy requirement.
    size : int
        Image side in pixels.
    patch : (4, 4, 3) float, optional
        Default :func:`solidray.paper_scene.ridge_patch`.
    """
    (level,) = check_levels([level])
    cp = ridge_patch() if patch is None else np.asarray(patch, dtype=np.float64)
    o, d = view_rays(size, cp)
    cfg = KernelConfig(bits=RENDER_BITS, max_depth=level, mode="nearest")
    hits = all_hits(cp[None], o, d, cfg)
    img = np.zeros(size * size, np.uint8)
    img[hits.ray] = shade(hits.normal, d[hits.ray])
    return img.reshape(size, size)


def level_path(out_dir, level: int) -> Path:
    """Where the image of ``level`` goes: ``OUT/patch_level_LL.png``."""
    return Path(out_dir) / f"patch_level_{level:02d}.png"


def prepare_out_dir(out_dir) -> Path:
    """Create ``out_dir`` if needed; ValueError if it cannot be written."""
    path = Path(out_dir)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create output directory {path}: {exc.strerror or exc}") from None
    if not path.is_dir() or not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"output directory {path} is not writable")
    return path


def render(levels=DEFAULT_LEVELS, out_dir="out", size: int = IMAGE_SIZE) -> list[Path]:
    """Write one 8-bit grey PNG per maximum subdivision level; return their paths."""
    lv = check_levels(levels)
    if not isinstance(size, (int, np.integer)) or isinstance(size, bool) or not 1 <= size <= MAX_SIZE:
        raise ValueError(f"size must be an integer from 1 to {MAX_SIZE}, got {size!r}")
    path = prepare_out_dir(out_dir)
    written = []
    for level in lv:
        target = level_path(path, level)
        try:
            Image.fromarray(render_level(level, size), mode="L").save(target)
        except OSError as exc:
            raise ValueError(f"cannot write {target}: {exc.strerror or exc}") from None
        written.append(target)
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--levels", type=int, nargs="+", default=list(DEFAULT_LEVELS),
                        metavar="D", help="maximum subdivision levels, one image each "
                                          f"(default {' '.join(map(str, DEFAULT_LEVELS))})")
    parser.add_argument("--out", default="out", metavar="DIR",
                        help="output directory (default ./out)")
    parser.add_argument("--size", type=int, default=IMAGE_SIZE, metavar="N",
                        help=f"image side in pixels (default {IMAGE_SIZE}, the paper's)")


def run(args) -> int:
    for p in render(args.levels, args.out, args.size):
        print(p)
    return 0
