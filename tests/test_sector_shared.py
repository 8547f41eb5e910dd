"""Shared stretches (merges, diverges) and arrival streams of the sector model, and their SectorSet tensors."""

import warnings

import numpy as np
import pytest
import torch

from atc_torchrl.airspace import Sector, SectorSet, Shared, load_sector, resolve_case
from atc_torchrl.airspace.sector import SectorWarning
from atc_torchrl.errors import ConfigError

# Centre on the equator: the equator maps to y = 0 exactly, so R0 below is one straight line.
MERGE = {"name": "merge", "center": [0.0, 1.0], "routes": [
    {"name": "R0", "waypoints": [[0.0, 0.0], [0.0, 1.0], [0.0, 2.0]]},
    {"name": "R1", "waypoints": [[0.5, 0.2], [0.0, 1.0], [0.0, 2.0]]},  # joins R0 at (0, 1) at ~32 deg
    {"name": "R2", "waypoints": [[0.6, 1.5], [-0.6, 1.5]]},  # crosses the shared stretch
]}
DIVERGE = {"name": "diverge", "center": [0.0, 1.0], "routes": [
    {"name": "R0", "waypoints": [[0.0, 0.0], [0.0, 1.0], [0.0, 2.0]]},
    {"name": "R1", "waypoints": [[0.0, 0.0], [0.0, 1.0], [0.6, 1.8]]},  # leaves R0 at (0, 1)
    {"name": "R2", "waypoints": [[-0.5, 0.3], [-0.5, 1.8]]},  # its own stream, crossing nothing
]}
# The old loader's crossings of A, B, C (s_a, s_b, angle): the shared-stretch code must not move them.
ABC = {"A": [(0, 1, 112.810157747, 111.815352696, 17.755360362)],
       "B": [(0, 2, 55.734472268, 74.560252635, 90.000006601), (1, 2, 55.243841263, 39.882864367, 89.999993399)],
       "C": [(0, 1, 103.549509436, 89.429654339, 38.306096063), (0, 2, 189.063619968, 131.334969061, 79.484525225),
             (1, 2, 184.469797318, 71.416860458, 117.790621288)]}


def quiet(d):
    with warnings.catch_warnings():
        warnings.simplefilter("error", SectorWarning)  # an exactly shared stretch must not warn
        return Sector.from_dict(d)


def test_merge_is_one_shared_stretch_and_its_merge_point_a_crossing():
    sec = quiet(MERGE)
    c0, c1 = sec.cum_dist[0], sec.cum_dist[1]
    (sh,) = sec.shared
    assert sh == Shared(0, 1, c0[1], c0[2], c1[1], c1[2]) and sh.length == pytest.approx(c1[2] - c1[1], abs=1e-9)
    assert sec.shared_between(1, 0) is sh and sec.shared_between(0, 2) is None
    assert sec.streams == [[0], [1], [2]]
    merge = sec.crossings_between(0, 1)
    assert len(merge) == 1 and (merge[0].s_a, merge[0].s_b) == pytest.approx((c0[1], c1[1]))
    assert merge[0].lon == pytest.approx(1.0, abs=1e-9) and 25 < merge[0].angle_deg < 40
    # R2 crosses the shared stretch: once on each route, at the same place and the stretch's own offset
    (x0,), (x1,) = sec.crossings_between(0, 2), sec.crossings_between(1, 2)
    assert (x0.x, x0.y) == pytest.approx((x1.x, x1.y), abs=1e-6)
    assert x1.s_a - x0.s_a == pytest.approx(sh.b0 - sh.a0, abs=1e-6)


def test_diverge_shares_the_start_and_is_one_stream():
    sec = quiet(DIVERGE)
    (sh,) = sec.shared
    assert (sh.route_a, sh.route_b, sh.a0, sh.b0) == (0, 1, 0.0, 0.0)
    assert sh.a1 == pytest.approx(sec.cum_dist[0][1]) and sh.b1 == pytest.approx(sh.a1)
    assert sec.streams == [[0, 1], [2]]
    (div,) = sec.crossings  # the diverge point only: R2 is clear of both
    assert (div.s_a, div.s_b) == pytest.approx((sh.a1, sh.b1)) and 25 < div.angle_deg < 45


def test_crossings_inside_a_turning_shared_stretch_are_not_reported():
    # the shared stretch turns at (0.3, 1.8): its legs meet end to end there, which is no crossing
    d = {"center": [0.0, 1.0], "routes": [
        {"waypoints": [[0.0, 0.0], [0.0, 1.0], [0.3, 1.8], [0.3, 2.5]]},
        {"waypoints": [[0.6, 0.3], [0.0, 1.0], [0.3, 1.8], [0.3, 2.5]]}]}
    sec = quiet(d)
    (sh,) = sec.shared
    (c,) = sec.crossings
    assert c.s_a == pytest.approx(sh.a0) and sh.a1 == pytest.approx(sec.route_length[0])


def test_two_shared_stretches_are_a_config_error_naming_the_routes():
    d = {"routes": [
        {"name": "north", "waypoints": [[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [0.0, 3.0], [0.0, 4.0]]},
        {"name": "south", "waypoints": [[0.5, 0.5], [0.0, 1.0], [0.0, 2.0], [-0.5, 2.5], [0.0, 3.0], [0.0, 4.0]]}]}
    with pytest.raises(ConfigError, match="'north' and 'south' share 2 separate stretches.*at most one") as e:
        Sector.from_dict(d)
    assert "\n" not in str(e.value)


def test_opposite_way_sharing_and_near_collinear_overlaps_still_warn():
    opposite = {"center": [0.0, 1.0], "routes": [
        {"waypoints": [[0.0, 0.0], [0.0, 1.0], [0.0, 2.0]]},
        {"waypoints": [[0.0, 2.0], [0.0, 1.0], [0.5, 0.5]]}]}
    with pytest.warns(SectorWarning, match="opposite ways"):
        sec = Sector.from_dict(opposite)
    assert sec.shared == []
    # R1 runs along R0's line but through a waypoint of its own: not the same waypoints, so it warns
    near = {"center": [0.0, 1.0], "routes": [
        {"waypoints": [[0.0, 0.0], [0.0, 2.0]]},
        {"waypoints": [[0.5, 0.2], [0.0, 1.0], [0.0, 2.0]]}]}
    with pytest.warns(SectorWarning, match="the same way"):
        assert Sector.from_dict(near).shared == []


@pytest.mark.parametrize("case", ["A", "B", "C"])
def test_builtin_cases_load_as_before(case):
    sec = load_sector(case)
    got = [(c.route_a, c.route_b, c.s_a, c.s_b, c.angle_deg) for c in sec.crossings]
    assert [g[:2] for g in got] == [w[:2] for w in ABC[case]]
    np.testing.assert_allclose([g[2:] for g in got], [w[2:] for w in ABC[case]], rtol=0, atol=1e-8)
    assert sec.shared == [] and sec.streams == [[r] for r in range(sec.num_routes)]


def test_sector_set_trail_tensors_are_symmetric():
    ss = SectorSet([load_sector("A"), quiet(MERGE), quiet(DIVERGE)])  # global routes: A 0-1, merge 2-4, diverge 5-7
    a0, a1, off = ss.trail_a0, ss.trail_a1, ss.trail_off
    assert a0.shape == a1.shape == off.shape == (8, 8) and a0.dtype == torch.float32
    has = a0 >= 0
    assert has.nonzero().tolist() == [[2, 3], [3, 2], [5, 6], [6, 5]]
    assert (a0[~has] == -1).all() and (a1[~has] == -1).all() and (off[~has] == 0).all()
    torch.testing.assert_close(a0.T, a0 + off, rtol=0, atol=1e-4)  # (b, a) from (a, b), where a stretch is
    torch.testing.assert_close(a1.T, a1 + off, rtol=0, atol=1e-4)
    torch.testing.assert_close(off.T, -off, rtol=0, atol=0)
    merge = quiet(MERGE).shared[0]
    assert a0[2, 3].item() == pytest.approx(merge.a0, abs=1e-4) and a1[3, 2].item() == pytest.approx(merge.b1, abs=1e-4)
    assert off[2, 3].item() == pytest.approx(merge.b0 - merge.a0, abs=1e-4)
    assert ss.trail_a0[5, 6] == 0 and ss.trail_off[5, 6] == 0  # a diverge: both from their start
    assert ss.has_shared and ss.to("cpu").has_shared and not SectorSet(resolve_case("D")).has_shared


def test_sector_set_stream_tensors_and_device_move():
    ss = SectorSet([load_sector("A"), quiet(DIVERGE)])
    assert ss.num_streams.tolist() == [2, 2] and ss.has_diverge
    assert ss.stream_routes.tolist() == [[[0, -1], [1, -1]], [[0, 1], [2, -1]]]
    assert ss.stream_branches.tolist() == [[1, 1], [2, 1]]
    abc = SectorSet(resolve_case("D"))
    assert not abc.has_diverge and abc.stream_routes.shape == (3, 3, 1) and abc.num_streams.tolist() == [2, 3, 3]
    assert abc.stream_branches.tolist() == [[1, 1, 0], [1, 1, 1], [1, 1, 1]] and (abc.trail_a0 == -1).all()
    moved = ss.to("cpu")
    for k in ("trail_a0", "trail_a1", "trail_off", "num_streams", "stream_routes", "stream_branches"):
        assert torch.equal(getattr(moved, k), getattr(ss, k))
    assert moved.has_diverge


def test_figure_marks_merges_diverges_and_stream_entries(tmp_path):
    from atc_torchrl.airspace.figure import sectors_png, topology_points

    merge, diverge = quiet(MERGE), quiet(DIVERGE)
    pm, pd = topology_points(merge), topology_points(diverge)
    assert len(pm["merge"]) == 1 and pm["diverge"] == [] and len(pm["entry"]) == 3
    np.testing.assert_allclose(pm["merge"][0], merge.waypoints_xy[0][1], atol=1e-9)
    assert pd["merge"] == [] and len(pd["diverge"]) == 1 and len(pd["entry"]) == 2
    assert sectors_png([merge, diverge], tmp_path / "m.png").stat().st_size > 0
