"""render-patch: the paper's images at several maximum subdivision levels."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from solidray.cli import main
from solidray.paper_scene import view_rays
from solidray.render import level_path, render

SIZE = 64
LEVELS = (3, 5, 7, 9, 12)


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    out = tmp_path_factory.mktemp("render")
    paths = render(LEVELS, out, SIZE)
    assert paths == [level_path(out, lv) for lv in LEVELS]
    imgs = {}
    for lv, p in zip(LEVELS, paths):
        with Image.open(p) as im:
            assert im.mode == "L" and im.size == (SIZE, SIZE)
            imgs[lv] = np.asarray(im).astype(int)
    return imgs


def test_images_converge_with_level(images):
    ref = images[12]
    err = []
    for lv in LEVELS[:-1]:
        a = images[lv]
        fg = (a > 0) & (ref > 0)
        err.append(np.abs(a - ref)[fg].mean())
    # level 3 is far from the converged image, each level closer, 9 within a grey level
    assert err[0] > 5.0
    assert err[0] > err[1] > err[2] > err[3]
    assert err[3] < 1.0


def test_level_3_is_blocky_level_9_smooth(images):
    def kinks(a):
        # fraction of patch pixels where the shading bends sharply (a box edge)
        d2 = np.abs(a[:, 2:] - 2 * a[:, 1:-1] + a[:, :-2])
        inside = (a[:, 2:] > 0) & (a[:, 1:-1] > 0) & (a[:, :-2] > 0)
        return (d2[inside] > 4).mean()
    assert kinks(images[3]) > 3 * kinks(images[9])
    # coarse boxes overhang the patch: a larger outline
    assert (images[3] > 0).sum() > (images[9] > 0).sum()


def test_patch_spans_the_view(images):
    fg = images[12] > 0
    cols = np.nonzero(fg.any(axis=0))[0]
    rows = np.nonzero(fg.any(axis=1))[0]
    assert max(cols[-1] - cols[0], rows[-1] - rows[0]) >= SIZE - 2
    assert fg.mean() > 0.4
    o, d = view_rays(8)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)


def test_bad_levels_and_out_dir(tmp_path, capsys):
    for levels in ([0], [49], [3, -1], []):
        with pytest.raises(ValueError):
            render(levels, tmp_path, 8)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError):
        render([3], blocker / "sub", 8)
    with pytest.raises(ValueError):
        render([3], tmp_path, 0)
    for argv in (["--levels", "0"], ["--levels", "3", "--out", str(blocker)],
                 ["--size", "-3"]):
        assert main(["render-patch", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error" in err[0]


def test_cli_writes_files(tmp_path, capsys):
    assert main(["render-patch", "--levels", "4", "--out", str(tmp_path), "--size", "16"]) == 0
    assert level_path(tmp_path, 4).is_file()
    assert str(level_path(tmp_path, 4)) in capsys.readouterr().out
