"""Tests of solidray.viz: the geometry it draws (subpatch boxes, trimmed surface, rays), a
headless render of a shipped model read back pixel by pixel, and the ``show`` command's
errors.

The picture is checked against the camera that drew it: span midpoints, points on the
rays outside the model and box edges are projected with the camera's composite matrix
and the pixels near them must have the colour of what is drawn there (by hue, since the
surface in front is translucent and shaded).
"""
from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from solidray import cli, viz

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
MODEL = MODELS / "box_with_holes.step"
SIZE = (640, 480)


# ---------------------------------------------------------------------------------------
# Helpers


def _render_probe() -> str | None:
    """None when off-screen rendering works here; else why not (run in a subprocess, so
    that a GL failure cannot take pytest down)."""
    code = textwrap.dedent("""
        from solidray import viz
        pv = viz._pyvista()
        pl = viz._plotter(pv, False, (64, 48))
        pl.add_mesh(pv.Sphere(), color=(1.0, 0.0, 0.0))
        img = pl.screenshot()
        pl.close()
        assert img.shape[:2] == (48, 64) and img[..., 0].max() > 200 and img[..., 1].min() < 50, "blank image"
        print("ok")
    """)
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=120, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return "off-screen render probe timed out"
    if r.returncode == 0 and "ok" in r.stdout:
        return None
    tail = " ".join((r.stderr or r.stdout).strip().splitlines()[-3:])
    return f"off-screen rendering (VTK EGL/OSMesa) does not work here: {tail}"


@pytest.fixture(scope="module")
def can_render():
    why = _render_probe()
    if why:
        pytest.skip(why)


def _read_png(path):
    from PIL import Image
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(np.float64) / 255.0


def _hsv(img):
    from matplotlib.colors import rgb_to_hsv
    return rgb_to_hsv(img)


def _near(mask, px, radius=2):
    """Per pixel position (col, row): does mask hold anywhere within radius?"""
    h, w = mask.shape
    out = []
    for c, r in np.rint(px).astype(int):
        r0, r1 = max(r - radius, 0), min(r + radius + 1, h)
        c0, c1 = max(c - radius, 0), min(c + radius + 1, w)
        out.append(bool(mask[r0:r1, c0:c1].any()) if r0 < r1 and c0 < c1 else False)
    return np.array(out)


def _is_span(hsv):
    # red (seen through the translucent blue surface it shifts towards magenta)
    return ((hsv[..., 0] > 0.88) | (hsv[..., 0] < 0.03)) & (hsv[..., 1] > 0.45) & (hsv[..., 2] > 0.35)


def _is_surface(hsv):
    return (hsv[..., 0] > 0.55) & (hsv[..., 0] < 0.7) & (hsv[..., 1] > 0.12)


def _is_warning(hsv):
    return (hsv[..., 0] > 0.04) & (hsv[..., 0] < 0.14) & (hsv[..., 1] > 0.5) & (hsv[..., 2] > 0.6)


def _in_image(px, margin=4):
    return (px[:, 0] > margin) & (px[:, 0] < SIZE[0] - margin) & \
        (px[:, 1] > margin) & (px[:, 1] < SIZE[1] - margin)


def _long_spans(view, min_pixels=24):
    """Spans whose projection is long enough that the entry/exit markers leave their
    midpoint free."""
    a = view.to_pixels(view.span_points(0.0))
    b = view.to_pixels(view.span_points(1.0))
    return np.linalg.norm(b - a, axis=1) >= min_pixels


# ---------------------------------------------------------------------------------------
# Geometry


def _bezier(cp, s, t):
    from math import comb
    bs = np.array([comb(3, i) * s ** i * (1 - s) ** (3 - i) for i in range(4)])
    bt = np.array([comb(3, j) * t ** j * (1 - t) ** (3 - j) for j in range(4)])
    return np.einsum("i,j,ijk->k", bs, bt, cp)


def test_subpatch_is_the_patch_restricted():
    rng = np.random.default_rng(7)
    cp = rng.normal(size=(5, 4, 4, 3))
    u0 = rng.uniform(0, 0.6, 5)
    v0 = rng.uniform(0, 0.6, 5)
    u1 = u0 + rng.uniform(0.01, 0.4, 5)
    v1 = v0 + rng.uniform(0.01, 0.4, 5)
    sub = viz.subpatch_control_points(cp, u0, u1, v0, v1)
    lo, hi = viz.subpatch_boxes(cp, u0, u1, v0, v1)
    for k in range(5):
        for s, t in [(0, 0), (1, 1), (0.3, 0.8), (0.9, 0.2)]:
            want = _bezier(cp[k], u0[k] + s * (u1[k] - u0[k]), v0[k] + t * (v1[k] - v0[k]))
            assert np.allclose(_bezier(sub[k], s, t), want, atol=1e-12)
            assert np.all(want >= lo[k] - 1e-12) and np.all(want <= hi[k] + 1e-12)
    # the whole parameter square gives the patch back; a box is no larger than the patch's
    assert np.allclose(viz.subpatch_control_points(cp, np.zeros(5), np.ones(5), np.zeros(5),
                                                   np.ones(5)), cp, atol=1e-14)
    assert np.all(lo >= cp.min(axis=(1, 2)) - 1e-12) and np.all(hi <= cp.max(axis=(1, 2)) + 1e-12)


def test_bad_geometry_input_is_refused():
    # (a helper's hunt, session 13: NaN boxes, u0 > u1 and broadcast lengths were taken,
    # a zero or NaN ray direction gave NaN rays)
    cp = np.random.default_rng(1).normal(size=(2, 4, 4, 3))
    for args in ([[np.nan, 0], [0.2, 1], [0, 0], [1, 1]], [[0.6, 0], [0.2, 1], [0, 0], [1, 1]],
                 [[0], [0.2], [0], [1]]):
        with pytest.raises(viz.VizError):
            viz.subpatch_boxes(cp, *args)
    for d in ([0.0, 0.0, 0.0], [np.nan, 0.0, 1.0], [1.0, 0.0]):
        with pytest.raises(viz.VizError, match="direction"):
            viz.choose_rays(cp, 5, direction=d)
    # (session 14's reread: a direction whose norm overflows gave NaN rays too)
    huge = viz.choose_rays(cp, 5, direction=[1e308, 1e308, 1e308])
    same = viz.choose_rays(cp, 5, direction=[1.0, 1.0, 1.0])
    np.testing.assert_allclose(huge[1], same[1], atol=1e-15)
    assert np.isfinite(huge[0]).all()


def test_rays_cross_the_model_from_outside():
    from solidray.cad_import import load_step
    m = load_step(MODEL)
    o, d, lengths = viz.choose_rays(m, 30)
    assert o.shape == d.shape == (30, 3) and lengths.shape == (30,)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    # generic: along no axis or axis plane
    assert np.all(np.abs(d[0]) > 0.2)
    cp = m.patches.control_points
    lo, hi = cp.min(axis=(0, 1, 2)), cp.max(axis=(0, 1, 2))
    outside = lambda p: np.any((p < lo) | (p > hi), axis=1)  # noqa: E731
    assert outside(o).all() and outside(o + lengths[:, None] * d).all()
    mid = o + 0.5 * lengths[:, None] * d
    assert (~outside(mid)).mean() > 0.8
    with pytest.raises(ValueError, match="rays"):
        viz.choose_rays(m, 0)


def test_surface_is_trimmed():
    # The drawn surface's area is the solid's (OCCT's), holes cut out; untrimmed it is
    # larger by the discs of the holes (top and bottom)
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps
    from solidray.cad_import import load_step
    m = load_step(MODEL)
    props = GProp_GProps()
    BRepGProp.SurfaceProperties_s(m.occt_solid(0), props)
    area = props.Mass()
    surf = viz.surface_mesh(m)
    assert surf.n_cells > 0 and "Normals" in surf.point_data and "patch" in surf.cell_data
    assert surf.area == pytest.approx(area, rel=2e-3)
    whole = viz.surface_mesh(m.patches)
    holes = sum(np.pi * r * r for r in (5.0, 4.0, 3.0))
    assert whole.area - surf.area == pytest.approx(2 * holes, rel=0.02)
    # normals point out of the box: on the top face (z = 10) they are +z (points on its
    # edges also belong to the side faces and the holes' walls, with horizontal normals)
    top = np.abs(surf.points[:, 2] - 10.0) < 1e-9
    nz = surf.point_data["Normals"][top, 2]
    assert top.sum() > 100 and (nz > 0.99).mean() > 0.8 and nz.min() > -1e-9


def test_import_is_lazy():
    code = ("import sys, solidray.viz, solidray.cli, solidray.allhits; "
            "bad = [m for m in ('pyvista', 'vtk', 'vtkmodules') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


# ---------------------------------------------------------------------------------------
# The picture


@pytest.fixture(scope="module")
def picture(can_render, tmp_path_factory):
    out = tmp_path_factory.mktemp("viz") / "box.png"
    view = viz.show(MODEL, rays=16, depth=3, screenshot=out, window_size=SIZE)
    return view, _read_png(out)


def test_screenshot_is_written(picture):
    view, img = picture
    assert img.shape == (SIZE[1], SIZE[0], 3)
    assert view.screenshot is not None and view.screenshot.stat().st_size > 10_000
    assert view.counts["spans"] >= 8 and view.counts["inconsistent"] == 0
    # the background (white) is in the corners
    assert np.all(img[[2, 2, -3, -3], [2, -3, 2, -3]] > 0.97)


def test_spans_are_drawn_where_they_project(picture):
    view, img = picture
    hsv = _hsv(img)
    long = _long_spans(view)
    px = view.to_pixels(view.span_points(0.5))[long]
    assert len(px) >= 6 and _in_image(px).all()
    hit = _near(_is_span(hsv), px)
    # a midpoint can be hidden behind a box edge or seen through several surface layers
    assert hit.mean() >= 0.85, (hit, px)
    # not everywhere: far from the spans there is no span colour ...
    assert _is_span(hsv).mean() < 0.05
    # ... and on the rays where they are outside the model's box there is none either
    s = view.spans
    first = np.array([s.t_enter[s.ray == r].min() if np.any(s.ray == r) else view.lengths[r]
                      for r in range(len(view.origins))])
    t = 0.25 * np.minimum(first, 0.1 * view.lengths)   # before the box
    outside = view.to_pixels(view.origins + t[:, None] * view.directions)
    ok = _in_image(outside)
    assert ok.sum() >= 8
    assert _near(_is_span(hsv), outside[ok], radius=1).mean() < 0.2


def test_model_and_boxes_are_drawn(picture):
    view, img = picture
    hsv = _hsv(img)
    # the surface: blue, over a good part of the picture
    assert _is_surface(hsv).mean() > 0.15
    # the centre of the model is on the surface colour
    cp_centre = np.array([[0.0, 0.0, 0.0]])
    c, r = np.rint(view.to_pixels(cp_centre)[0]).astype(int)
    assert _is_surface(hsv[r - 3:r + 4, c - 3:c + 4]).mean() > 0.3
    # result boxes at depth 3: dark lines at the middle of their edges
    on = view.box_on_face
    assert view.depth == 3 and on.sum() >= 20
    lo, hi = view.box_lo[on], view.box_hi[on]
    mid = np.column_stack([0.5 * (lo[:, 0] + hi[:, 0]), lo[:, 1], lo[:, 2]])
    px = view.to_pixels(mid)
    dark = hsv[..., 2] < 0.55
    assert _near(dark, px[_in_image(px)], radius=1).mean() >= 0.8


def test_inconsistent_rays_in_warning_colour(can_render, tmp_path, monkeypatch):
    import solidray.grouping as grouping
    real = grouping.spans
    bad = np.array([4, 9])

    def spans(*args, **kwargs):
        # what grouping reports for rays it could not resolve: no spans, no crossings
        s = real(*args, **kwargs)
        keep = ~np.isin(s.ray, bad)
        ck = ~np.isin(s.crossings.ray, bad)
        cr = dataclasses.replace(s.crossings, **{f: getattr(s.crossings, f)[ck]
                                                 for f in s.crossings.__dataclass_fields__})
        return dataclasses.replace(s, ray=s.ray[keep], solid=s.solid[keep],
                                   t_enter=s.t_enter[keep], t_exit=s.t_exit[keep],
                                   inconsistent=bad, inconsistent_solid=np.zeros(2, np.int64),
                                   reason=np.array(["test", "test"], dtype=object), crossings=cr)

    monkeypatch.setattr(grouping, "spans", spans)
    out = tmp_path / "bad.png"
    view = viz.show(MODEL, rays=16, screenshot=out, window_size=SIZE, legend=False)
    assert view.counts["inconsistent"] == 2
    hsv = _hsv(_read_png(out))
    warn = _is_warning(hsv)
    for r in bad:
        t = np.linspace(0.02, 0.98, 25) * view.lengths[r]
        px = view.to_pixels(view.origins[r] + t[:, None] * view.directions[r])
        # orange along the ray (where it is not behind the translucent surface)
        assert _near(warn, px[_in_image(px)], radius=2).mean() > 0.3
    # the consistent rays are not drawn in the warning colour
    good = [r for r in range(16) if r not in bad]
    t = 0.05 * view.lengths[good]
    px = view.to_pixels(view.origins[good] + t[:, None] * view.directions[good])
    assert _near(warn, px[_in_image(px)], radius=1).mean() < 0.2


# ---------------------------------------------------------------------------------------
# The command


@pytest.fixture
def show_cli(monkeypatch):
    monkeypatch.setitem(cli.COMMANDS, "show", ("solidray.viz", "draw rays, spans and patches"))
    return cli.main


def test_cli_writes_screenshot(can_render, show_cli, tmp_path, capsys):
    out = tmp_path / "shot.png"
    rc = show_cli(["show", str(MODEL), "--rays", "6", "--screenshot", str(out),
                   "--size", "320", "240"])
    assert rc == 0
    assert _read_png(out).shape == (240, 320, 3)
    assert "6 rays" in capsys.readouterr().out


@pytest.mark.parametrize("args, words", [
    (["missing.step"], "file not found"),
    (["bad/not_step.step"], "not a STEP file"),
    (["bad/truncated.step"], "truncated"),
    (["bad/surfaces_only.step"], "no closed solid"),
    (["bad/open_shell.step"], "no closed solid"),
    (["box_with_holes.step", "--rays", "0"], "rays must be"),
    (["box_with_holes.step", "--depth", "0"], "depth must be"),
    (["box_with_holes.step", "--screenshot", "out.jpg"], "must be a .png"),
    (["box_with_holes.step", "--screenshot", "no/such/dir/out.png"], "does not exist"),
])
def test_cli_bad_input(show_cli, tmp_path, capsys, args, words):
    args = [str(MODELS / args[0])] + [str(tmp_path / a) if a.endswith("png") or a.endswith("jpg")
                                      else a for a in args[1:]]
    rc = show_cli(["show"] + args + (["--screenshot", str(tmp_path / "x.png")]
                                     if "--screenshot" not in args else []))
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("solidray show: error: ")
    assert words in err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="display check is for X/Wayland")
def test_cli_without_display_needs_screenshot(show_cli, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    rc = show_cli(["show", str(MODEL)])
    err = capsys.readouterr().err
    assert rc == 2 and "--screenshot" in err and len(err.strip().splitlines()) == 1
