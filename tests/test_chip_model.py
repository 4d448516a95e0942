"""The chip model: hand-computed arithmetic, a ratio measured by the kernel, the CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest

from solidray import chip_model as cm
from solidray.allhits import Hits, all_hits
from solidray.cli import main
from solidray.kernel import KernelConfig

EX1, PAPER1 = cm.EXAMPLES["I"]
EX2, PAPER2 = cm.EXAMPLES["II"]


# ---------------------------------------------------------------------------------------
# Arithmetic, by hand


def test_stage_length_matches_the_paper_tables_and_the_kernel():
    assert cm.stage_length(9, 2) == 5 == EX1.stage_length          # (9 - 1) / 2 + 1
    assert cm.stage_length(21, 3) == 8 == EX2.stage_length         # 20 / 3 + 1 = 7.67 -> 8
    for d, n in ((9, 2), (21, 3), (7, 1), (12, 5)):
        assert cm.stage_length(d, n) == KernelConfig(bits=24, max_depth=d, stages=n).stage_length


def test_cycles_per_subdivision_by_hand():
    # Example I: 12 data bits + 6 x 5 buffer bits, shared by 3 chains: 42 / 3
    assert cm.cycles_per_subdivision(12, 5.0, 3) == 14.0
    # Example II: 24 + 6 x 8, one chain
    assert cm.cycles_per_subdivision(24, 8.0, 1) == 72.0
    # Enough chains: never faster than one word of L bits per pass
    assert cm.cycles_per_subdivision(12, 5.0, 8) == 12.0


def test_buffer_stages_by_hand():
    assert cm.buffer_stages(9, 2, "chain") == 5.0
    # stored sets at depths 0 and 4: passes at d = 0..8 use 1,2,3,4, 1,2,3,4,5 stages
    assert [cm.active_stages(d, 9, 2) for d in range(9)] == [1, 2, 3, 4, 1, 2, 3, 4, 5]
    assert cm.buffer_stages(9, 2, "active") == pytest.approx(25 / 9)
    # D = 21, N = 3: stored at 0, 7, 14; 1..7 three times, mean 4
    assert cm.buffer_stages(21, 3, "active") == 4.0
    # one stage: everything from the original, 1..D
    assert cm.buffer_stages(4, 1, "active") == 2.5
    # never more than the chain's Ds stages; all of them when N divides D - 1
    assert max(cm.active_stages(d, 21, 3) for d in range(21)) == 7 <= cm.stage_length(21, 3)
    assert max(cm.active_stages(d, 9, 2) for d in range(9)) == cm.stage_length(9, 2)
    with pytest.raises(ValueError):
        cm.buffer_stages(9, 2, "bogus")


def test_io_estimate_reproduces_the_papers_pins():
    io = cm.io_estimate(12, 12.0 ** 2)
    assert (io["patch_bits"], io["ray_bits"], io["result_bits"]) == (576, 72, 36)
    # 108 bits in 72 I/O cycles -> 2 pins; 576 / 72 = 8 more for a new patch
    assert (io["pins_rays_results"], io["pins_new_patch"]) == (2, 8)
    io = cm.io_estimate(24, 24.0 ** 2)
    assert (io["pins_rays_results"], io["pins_new_patch"]) == (1, 4)     # 216/288, 1152/288


def test_estimate_arithmetic_by_hand():
    m = cm.Measurement(rays=100, pairs=40, subdivisions=300, nodes=1201, results=20,
                       intersections=20, mode="nearest", frame="world")
    r = cm.estimate(EX1, m, "chain", PAPER1)
    assert r["subdivisions_per_intersection"] == 15.0
    assert r["cycles_per_subdivision"] == 14.0
    assert r["cycles_per_intersection"] == 210.0
    assert r["microseconds_per_intersection"] == pytest.approx(210 / 20)        # 20 MHz
    assert r["microseconds_per_intersection_with_rays"] == pytest.approx(210 / 20 / 4)
    assert r["latency_hidden_cycles"] == 11 * 14.0
    assert r["deviation"]["microseconds_per_intersection"] == pytest.approx(10.5 / 15 - 1)
    assert r["io"]["model"]["serial_cycles_per_intersection"] == 210 / 4


def test_bad_parameters_raise_valueerror():
    for kw in (dict(bits=40), dict(max_depth=0), dict(stages=0), dict(chains=0),
               dict(patches_in_flight=-1), dict(rays_per_patch=0)):
        fields = dict(bits=12, max_depth=9, stages=2, chains=3, patches_in_flight=11,
                      rays_per_patch=4)
        fields.update(kw)
        with pytest.raises(ValueError):
            cm.ChipParameters(**fields)


# ---------------------------------------------------------------------------------------
# The measured ratio comes from the kernel


def test_measured_ratio_is_the_kernels_and_moves_with_depth():
    cp, o, d = cm.workload(40)
    ratios = []
    for depth in (5, 9, 13):
        params = cm.ChipParameters(bits=16, max_depth=depth, stages=1, chains=1,
                                   patches_in_flight=1, rays_per_patch=1)
        m = cm.measure(cp, o, d, params)
        h = all_hits(cp, o, d, KernelConfig(bits=16, max_depth=depth, mode="nearest",
                                            frame="world"))
        assert m.subdivisions == h.subdivisions.sum()
        assert m.intersections == np.unique(h.ray).size       # one patch: one per hit ray
        ratios.append(m.subdivisions_per_intersection)
    # deeper search, more passes per intersection: roughly proportional to D
    assert ratios[0] < ratios[1] < ratios[2]
    assert 1.3 < ratios[2] / ratios[0] < 4.0


def _hits(iu, iv, depth, ray=None):
    n = len(iu)
    side = 2.0 ** -depth
    u0 = np.asarray(iu, float) * side
    v0 = np.asarray(iv, float) * side
    z = np.zeros(n)
    return Hits(ray=np.zeros(n, int) if ray is None else np.asarray(ray), patch=np.zeros(n, int),
                u0=u0, u1=u0 + side, v0=v0, v1=v0 + side, t_in=z, t_out=z,
                depth=np.full(n, depth), normal=np.zeros((n, 3)), nodes=np.zeros(1, int),
                subdivisions=np.zeros(1, int), results=np.zeros(1, int), reduced=np.zeros(1, int),
                pairs=1)


def test_count_intersections_groups_touching_results():
    # squares (0,0), (1,1) touch at a corner; (5,5) is apart; another ray's (2,2) is its own
    h = _hits([0, 1, 5, 2], [0, 1, 5, 2], 4, ray=[0, 0, 0, 1])
    assert cm.count_intersections(h, "all") == 3
    assert cm.count_intersections(h, "nearest") == 2


def test_all_mode_counts_crossings_not_results():
    cp, o, d = cm.workload(24)
    params = cm.ChipParameters(bits=12, max_depth=9, stages=2, chains=3, patches_in_flight=11,
                               rays_per_patch=4)
    near = cm.measure(cp, o, d, params, "nearest")
    allm = cm.measure(cp, o, d, params, "all")
    # a ray crosses the ridge at most twice; all mode reports several results per crossing
    assert near.intersections <= allm.intersections <= 2 * near.intersections
    assert allm.results > 2 * allm.intersections


# ---------------------------------------------------------------------------------------
# Command line


def test_cli_json_round_trip(capsys):
    assert main(["chip-estimate", "--example", "II", "--size", "32", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("microseconds_per_intersection", "subdivisions_per_intersection",
                "cycles_per_subdivision"):
        assert isinstance(out[key], float)
    assert out["cycles_per_subdivision"] == 72.0
    assert out["paper"]["microseconds_per_intersection"] == 140.0
    assert out["parameters"]["stage_length"] == 8
    assert out["microseconds_per_intersection"] == pytest.approx(
        out["subdivisions_per_intersection"] * 72.0 / 20.0)
    assert out["io"]["paper_l_squared"]["pins_rays_results"] == 1


def test_cli_overrides_drop_the_paper_figure(capsys):
    assert main(["chip-estimate", "--depth", "6", "--chains", "1", "--size", "24", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["paper"] is None
    assert out["parameters"]["max_depth"] == 6
    assert out["cycles_per_subdivision"] == 12 + 6 * 4          # Ds = 5/2 -> 3 + 1 = 4


def test_cli_patch_file(tmp_path, capsys):
    from solidray.paper_scene import ridge_patch
    f = tmp_path / "p.npy"
    np.save(f, np.stack([ridge_patch(), ridge_patch() + [1.0, 0.0, 0.0]]))
    assert main(["chip-estimate", "--patches", str(f), "--size", "24", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["measurement"]["intersections"] > 0


@pytest.mark.parametrize("argv", [["--bits", "40"], ["--chains", "0"], ["--size", "0"],
                                  ["--rays", "0"], ["--bits", "12", "--depth", "30"],
                                  ["--patches", "/nonexistent/p.npy"]])
def test_cli_bad_options_exit_2_with_one_line(argv, capsys):
    assert main(["chip-estimate", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


def test_cli_camera_along_z_and_odd_patch_sets(tmp_path, capsys):
    # (a helper's hunt, session 13) an eye straight above a flat patch gave NaN rays; a
    # patch set scaled past the chip's range blamed the eye, an all-zero one printed
    # numpy warnings; a depth below the example's stages blamed --stages, not given
    u = np.linspace(0.0, 1.0, 4)
    flat = np.zeros((1, 4, 4, 3))
    flat[0, :, :, 0] = u[:, None]
    flat[0, :, :, 1] = u[None, :]
    f = tmp_path / "flat.npy"
    np.save(f, flat)
    assert main(["chip-estimate", "--patches", str(f), "--eye", "0.5", "0.5", "10",
                 "--size", "16", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["measurement"]["intersections"] > 0
    for arr, words in ((flat * 1e300, "control point coordinate"), (flat * 0.0, "same point")):
        np.save(f, arr)
        assert main(["chip-estimate", "--patches", str(f)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0]
    assert main(["chip-estimate", "--bits", "30", "--depth", "1", "--size", "8"]) == 0
    capsys.readouterr()


def test_cli_bad_patch_file(tmp_path, capsys):
    f = tmp_path / "bad.npy"
    np.save(f, np.zeros((2, 3, 3)))
    assert main(["chip-estimate", "--patches", str(f)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
