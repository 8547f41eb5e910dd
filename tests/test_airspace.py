"""Airspace geometry vs independent great-circle references, sector-file validation, SectorSet tensors."""

import dataclasses
import re
import warnings
from importlib import resources

import numpy as np
import pytest
import torch

from atc_torchrl.airspace import (
    EARTH_RADIUS_NM, Sector, SectorSet, aeqd_forward, aeqd_inverse, case_names, great_circle_nm,
    load_sector, resolve_case,
)
from atc_torchrl.airspace.sector import SectorWarning
from atc_torchrl.errors import ConfigError

# Rounded reference lengths (nm) from docs/reference/case_studies.md
REF_LENGTH = {"A": [224.6, 224.6], "B": [111.5, 110.5, 114.6], "C": [253.8, 224.6, 189.4]}
EXPECTED_PAIRS = {"A": [(0, 1)], "B": [(0, 2), (1, 2)], "C": [(0, 1), (0, 2), (1, 2)]}


# ---------------------------------------------------------------- independent 3-D vector references


def unit(lat, lon):
    p, l = np.radians(lat), np.radians(lon)
    return np.stack([np.cos(p) * np.cos(l), np.cos(p) * np.sin(l), np.sin(p)], axis=-1)


def vec_dist_nm(p, q):
    u, v = unit(*p), unit(*q)
    return EARTH_RADIUS_NM * np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1))


def gc_intersection(a0, a1, b0, b1, near):
    """Intersection of great circles a0-a1 and b0-b1 (normals' cross product), the one nearest `near`."""
    x = np.cross(np.cross(unit(*a0), unit(*a1)), np.cross(unit(*b0), unit(*b1)))
    x /= np.linalg.norm(x)
    if x @ unit(*near) < 0:
        x = -x
    return np.degrees(np.arcsin(x[2])), np.degrees(np.arctan2(x[1], x[0]))


# ---------------------------------------------------------------- geo


def test_great_circle_matches_vector_formula():
    rng = np.random.default_rng(0)
    lat1, lat2 = rng.uniform(-89, 89, (2, 500))
    lon1, lon2 = rng.uniform(-180, 180, (2, 500))
    ref = vec_dist_nm((lat1, lon1), (lat2, lon2))
    np.testing.assert_allclose(great_circle_nm(lat1, lon1, lat2, lon2), ref, atol=1e-6)
    assert great_circle_nm(0.0, 0.0, 0.0, 1.0) == pytest.approx(EARTH_RADIUS_NM * np.pi / 180)
    assert EARTH_RADIUS_NM == pytest.approx(3440.065, abs=1e-3)


def test_aeqd_keeps_distance_and_azimuth_from_centre_and_inverts():
    rng = np.random.default_rng(1)
    center = (41.3, -92.5)
    lat, lon = rng.uniform(30, 55, 400), rng.uniform(-110, -75, 400)
    xy = aeqd_forward(lat, lon, center)
    assert xy.shape == (400, 2)
    np.testing.assert_allclose(np.hypot(xy[:, 0], xy[:, 1]), great_circle_nm(*center, lat, lon), atol=1e-6)
    back_lat, back_lon = aeqd_inverse(xy[:, 0], xy[:, 1], center)
    np.testing.assert_allclose(back_lat, lat, atol=1e-9)
    np.testing.assert_allclose(back_lon, lon, atol=1e-9)
    # due north of the centre lies on the +y axis; the centre itself maps to the origin and back
    north = aeqd_forward(center[0] + 1.0, center[1], center)
    assert north[0] == pytest.approx(0.0, abs=1e-9) and north[1] == pytest.approx(EARTH_RADIUS_NM * np.pi / 180)
    np.testing.assert_allclose(aeqd_forward(*center, center), [0.0, 0.0], atol=1e-12)
    assert np.allclose(aeqd_inverse(0.0, 0.0, center), center)


# ---------------------------------------------------------------- case geometry vs the reference


@pytest.mark.parametrize("case", ["A", "B", "C"])
def test_route_lengths_match_great_circle_and_reference(case):
    sec = load_sector(case)
    ends = [(w[0], w[-1]) for w in sec.waypoints_latlon]
    gc = np.array([great_circle_nm(*p, *q) for p, q in ends])
    vec = np.array([vec_dist_nm(p, q) for p, q in ends])
    np.testing.assert_allclose(gc, vec, atol=1e-6)
    assert np.abs(sec.route_length - gc).max() < 0.02  # local AEQD polyline vs great circle
    # reference figures are rounded to 0.1 nm: allow half a unit of rounding plus the 0.02 above
    assert np.abs(sec.route_length - np.array(REF_LENGTH[case])).max() <= 0.05 + 0.02


@pytest.mark.parametrize("case", ["A", "B", "C"])
def test_crossings_match_great_circle_intersections(case):
    sec = load_sector(case)
    assert [(c.route_a, c.route_b) for c in sec.crossings] == EXPECTED_PAIRS[case]
    for c in sec.crossings:
        a, b = sec.waypoints_latlon[c.route_a], sec.waypoints_latlon[c.route_b]
        x = gc_intersection(a[0], a[-1], b[0], b[-1], near=(c.lat, c.lon))
        assert vec_dist_nm((c.lat, c.lon), x) < 0.1
        assert abs(c.s_a - vec_dist_nm(a[0], x)) < 0.1
        assert abs(c.s_b - vec_dist_nm(b[0], x)) < 0.1
        # the stored local point is the AEQD image of the stored lat/lon
        np.testing.assert_allclose(aeqd_forward(c.lat, c.lon, sec.center), [c.x, c.y], atol=1e-6)


def test_case_crossing_angles_and_location():
    (a,) = load_sector("A").crossings
    assert a.angle_deg == pytest.approx(18.0, abs=1.0)
    # The reference quotes "near (41.303, -92.564)", the lat/lon midpoint; the great circles meet 1.65 nm north.
    assert vec_dist_nm((a.lat, a.lon), (41.303, -92.564)) < 2.0
    assert (a.lat, a.lon) == pytest.approx((41.3306, -92.564), abs=2e-4)
    for c in load_sector("B").crossings:
        assert c.angle_deg == pytest.approx(90.0, abs=1.0)
    assert len(load_sector("C").crossings) == 3


# ---------------------------------------------------------------- polylines and SectorSet


def twice_crossing_sector():
    # R0 east along the equator; R1 a westbound V crossing it twice; R2 north-south, crossing R0 once.
    return Sector.from_dict({"name": "V", "routes": [
        {"name": "R0", "waypoints": [[0.0, 0.0], [0.0, 2.0]]},
        {"name": "R1", "waypoints": [[0.5, 1.5], [-0.5, 1.0], [0.5, 0.5]]},
        {"name": "R2", "waypoints": [[1.0, 1.8], [-1.0, 1.8]]},
    ]})


def test_polyline_crossing_twice_is_ordered_along_route():
    sec = twice_crossing_sector()
    c01 = sec.crossings_between(0, 1)
    assert len(c01) == 2 and c01[0].s_a < c01[1].s_a
    assert c01[0].lon == pytest.approx(0.75, abs=1e-3) and c01[1].lon == pytest.approx(1.25, abs=1e-3)
    assert c01[0].s_b > c01[1].s_b  # R1 flies west, so it meets them in the opposite order
    assert [c.s_b for c in sec.crossings_between(1, 0)] == sorted(c.s_b for c in c01)
    w = sec.waypoints_latlon[1]
    for c, seg in zip(c01, [(w[1], w[2]), (w[0], w[1])]):
        x = gc_intersection((0.0, 0.0), (0.0, 2.0), *seg, near=(c.lat, c.lon))
        assert vec_dist_nm((c.lat, c.lon), x) < 0.1
        assert abs(c.s_a - vec_dist_nm((0.0, 0.0), x)) < 0.1


def test_crossing_at_a_vertex_is_counted_once():
    # R1's middle vertex lies exactly on R0 (the equator through the centre maps to y = 0 exactly)
    sec = Sector.from_dict({"routes": [
        {"waypoints": [[0.0, 0.0], [0.0, 2.0]]},
        {"waypoints": [[0.5, 1.0], [0.0, 1.0], [-0.5, 1.2]]},
    ]})
    (c,) = sec.crossings
    assert c.s_b == pytest.approx(sec.cum_dist[1][1]) and c.s_a == pytest.approx(sec.route_length[0] / 2)


def test_cross_tensors_padding_and_symmetry():
    ss = SectorSet([twice_crossing_sector()])
    assert ss.cross_s_self.shape == (3, 3, 2) and ss.cross_count.tolist() == [[0, 2, 1], [2, 0, 0], [1, 0, 0]]
    assert ss.cross_s_self[0, 2, 1] == -1.0 and ss.cross_s_other[0, 2, 1] == -1.0
    assert (ss.cross_s_self[1, 2] == -1).all() and (ss.cross_s_self.diagonal() == -1).all()
    for a in range(3):
        for b in range(3):
            n = int(ss.cross_count[a, b])
            self_ab, other_ab = ss.cross_s_self[a, b, :n], ss.cross_s_other[a, b, :n]
            assert torch.equal(self_ab, self_ab.sort().values)
            assert torch.equal(self_ab, ss.cross_s_other[b, a, :n].sort().values)
            # each (self, other) pair of (a, b) is an (other, self) pair of (b, a)
            assert sorted(zip(self_ab.tolist(), other_ab.tolist())) == sorted(
                zip(ss.cross_s_other[b, a, :n].tolist(), ss.cross_s_self[b, a, :n].tolist()))


def xy_sector(name, routes):
    xys = [np.array(r, dtype=float) for r in routes]
    cums = [np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(x, axis=0).T))]) for x in xys]
    return Sector(name=name, route_names=[f"R{i}" for i in range(len(xys))], num_routes=len(xys),
                  center=(0.0, 0.0), waypoints_latlon=xys, waypoints_xy=xys, cum_dist=cums,
                  route_length=np.array([c[-1] for c in cums]), crossings=[])


def test_locate_matches_hand_computed_points():
    # route 0: 3-4-5 leg then 6 nm north (cum 0, 5, 11); route 1: 2 points only (padded to 3)
    ss = SectorSet([xy_sector("hand", [[[0, 0], [3, 4], [3, 10]], [[0, 0], [-10, 0]]])])
    assert ss.cum[1].tolist() == [0.0, 10.0, 10.0] and ss.wp[1, 2].tolist() == [-10.0, 0.0]
    route = torch.tensor([[0, 0, 0, 0], [0, 0, 1, 1]])
    s = torch.tensor([[2.5, 5.0, 8.0, 20.0], [-1.0, 11.0, 4.0, 50.0]])
    xy, d = ss.locate(route, s, with_heading=True)
    want = [[[1.5, 2.0], [3.0, 4.0], [3.0, 7.0], [3.0, 10.0]], [[0.0, 0.0], [3.0, 10.0], [-4.0, 0.0], [-10.0, 0.0]]]
    want_d = [[[0.6, 0.8], [0, 1], [0, 1], [0, 1]], [[0.6, 0.8], [0, 1], [-1, 0], [-1, 0]]]
    torch.testing.assert_close(xy, torch.tensor(want))
    torch.testing.assert_close(d, torch.tensor(want_d))
    assert torch.equal(ss.locate(route, s), xy)


def test_locate_on_case_routes_hits_waypoints_and_crossings():
    ss = SectorSet([load_sector("C")])
    g = torch.arange(3)
    torch.testing.assert_close(ss.locate(g, torch.zeros(3)), ss.wp[:, 0])
    torch.testing.assert_close(ss.locate(g, ss.length), ss.wp[:, -1])
    for c in load_sector("C").crossings:
        pa = ss.locate(torch.tensor(c.route_a), torch.tensor(c.s_a, dtype=torch.float32))
        pb = ss.locate(torch.tensor(c.route_b), torch.tensor(c.s_b, dtype=torch.float32))
        torch.testing.assert_close(pa, pb, atol=1e-3, rtol=0)
        torch.testing.assert_close(pa, torch.tensor([c.x, c.y], dtype=torch.float32), atol=1e-3, rtol=0)


def test_sector_set_case_d_global_indexing():
    sectors = resolve_case("d")
    assert [s.name for s in sectors] == ["A", "B", "C"]
    ss = SectorSet(sectors)
    assert ss.num_global == 8  # 2 + 3 + 3 routes
    assert ss.route_offset.tolist() == [0, 2, 5] and ss.num_routes.tolist() == [2, 3, 3]
    assert ss.route_sector.tolist() == [0, 0, 1, 1, 1, 2, 2, 2]
    assert ss.route_local.tolist() == [0, 1, 0, 1, 2, 0, 1, 2]
    other = ss.route_sector[:, None] != ss.route_sector[None, :]
    assert (ss.cross_count[other] == 0).all() and int(ss.cross_count.sum()) == 2 * (1 + 2 + 3)
    assert ss.wp.dtype == torch.float32 and ss.wp.shape == (8, 2, 2)
    torch.testing.assert_close(ss.length[5:], torch.tensor(load_sector("C").route_length, dtype=torch.float32))
    moved = ss.to("cpu")
    assert moved is not ss and moved.wp.device.type == "cpu" and moved.num_global == 8


# ---------------------------------------------------------------- loading and validation


def test_case_names_and_loading():
    assert case_names() == ["A", "B", "C", "D", "generated"]  # generated: the procedural pool (issue 27)
    assert load_sector("b").name == "B" and load_sector("B").num_routes == 3
    assert len(resolve_case("A")) == 1
    sec = load_sector("A")
    assert sec.center == pytest.approx((41.30315, -92.564)) and sec.route_names == ["R0", "R1"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        sec.name = "X"
    with pytest.raises(ValueError):
        sec.waypoints_xy[0][0, 0] = 1.0  # read-only arrays


def test_user_file_with_center(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text("center: [41.0, -93.0]\nroutes:\n  - {waypoints: [[41.0, -94.0], [41.0, -92.0]]}\n")
    for sec in (load_sector(p), load_sector(str(p)), resolve_case(str(p))[0]):
        assert sec.name == "mine" and sec.center == (41.0, -93.0) and sec.route_names == ["R0"]
        assert sec.crossings == [] and sec.route_length[0] == pytest.approx(great_circle_nm(41, -94, 41, -92), abs=0.02)


GOOD = "  - {name: R0, waypoints: [[41.0, -95.0], [41.5, -90.0]]}\n"
BAD_FILES = [
    ("routes: [[\n", "not valid YAML"),
    ("name: X\n", "routes"),
    ("routes: []\n", "routes"),
    ("- 1\n- 2\n", "top level"),
    ("routs:\n" + GOOD, "unknown key 'routs'"),
    ("routes:\n" + GOOD + "  - {name: R1, waypoints: [[41.0, -95.0]]}\n", "routes[1].waypoints"),
    ("routes:\n" + GOOD + "  - {name: R1, waypoints: [[41.0, -95.0, 3], [41, -90]]}\n", "routes[1].waypoints[0]"),
    ("routes:\n" + GOOD + "  - {name: R1, waypoints: [[41.0, -95.0], [abc, -90]]}\n", "routes[1].waypoints[1]"),
    ("routes:\n" + GOOD + "  - {name: R1, waypoints: [[41.0, .nan], [41, -90]]}\n", "routes[1].waypoints[0]"),
    ("routes:\n" + GOOD + "  - {name: R1, waypoints: [[41.0, -95.0], [41, .inf]]}\n", "routes[1].waypoints[1]"),
    ("routes:\n" + GOOD + "  - {name: R1, waypoints: [[91.0, -95.0], [41, -90]]}\n", "routes[1].waypoints[0]"),
    ("routes:\n" + GOOD + "  - {name: R1, waypoints: [[41.0, -95.0], [41, 181]]}\n", "routes[1].waypoints[1]"),
    ("routes:\n" + GOOD + "  - {name: R1, waypoints: [[41, -95], [41, -90], [41, -90]]}\n", "routes[1].waypoints[2]"),
    ("routes:\n" + GOOD + GOOD, "routes[1].name"),
    ("center: [41.0]\nroutes:\n" + GOOD, "center"),
]


@pytest.mark.parametrize("text,field", BAD_FILES)
def test_bad_sector_files_raise_config_error_naming_the_field(tmp_path, text, field):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_sector(p)
    msg = str(e.value)
    assert field in msg and str(p) in msg and "\n" not in msg


def test_bad_range_messages_say_what_is_allowed(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("routes:\n  - {waypoints: [[-95.0, 41.0], [-90.0, 41.5]]}\n")  # lon/lat swapped
    with pytest.raises(ConfigError, match=r"routes\[0\]\.waypoints\[0\]: latitude -95.0 is outside \[-90, 90\]"):
        load_sector(p)


def test_unknown_case_missing_file_and_case_d(tmp_path):
    with pytest.raises(ConfigError, match="unknown case 'Z'.*A, B, C, D.*path to a YAML"):
        load_sector("Z")
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match="not found") as e:
        load_sector(str(missing))
    assert str(missing) in str(e.value)
    with pytest.raises(ConfigError, match="resolve_case"):
        load_sector("D")
    with pytest.raises(ConfigError, match=r"routes\[0\]\.waypoints"):
        Sector.from_dict({"routes": [{"waypoints": [[1, 2]]}]}, source="<test>")


# ---------------------------------------------------------------- overlapping routes warn


def write_routes(tmp_path, routes, center=None, name="mine.yaml"):
    """A sector file in the shipped cases' format: one flow-style line per route."""
    lines = ([f"center: {list(center)}"] if center else []) + ["routes:"]
    lines += [f"  - {{name: R{i}, waypoints: {[[float(v) for v in p] for p in w]}}}" for i, w in enumerate(routes)]
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def load_quietly(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error", SectorWarning)  # any overlap warning fails the test
        return load_sector(path)


@pytest.mark.parametrize("case", ["A", "B", "C"])
def test_crossing_routes_do_not_warn(tmp_path, case):
    p = tmp_path / f"{case}.yaml"  # the shipped file, loaded as a user's file
    p.write_text(resources.files("atc_torchrl.airspace").joinpath("cases", f"{case}.yaml").read_text())
    assert len(load_quietly(p).crossings) == len(EXPECTED_PAIRS[case])
    load_quietly(case)
    # parallel routes 6 nm apart, and two routes meeting end to end on one line, share no stretch either
    load_quietly(write_routes(tmp_path, [[[41.0, -95.0], [41.0, -91.0]], [[41.1, -95.0], [41.1, -91.0]]]))
    load_quietly(write_routes(tmp_path, [[[41.0, -95.0], [41.0, -93.0]], [[41.0, -93.0], [41.0, -91.0]]]))


@pytest.mark.parametrize("reverse", [False, True])
def test_identical_routes_warn(tmp_path, reverse):
    w = load_sector("C").waypoints_latlon[0].tolist()
    p = write_routes(tmp_path, [w, w[::-1] if reverse else w])
    with pytest.warns(SectorWarning) as rec:
        load_sector(p)
    (msg,) = [str(r.message) for r in rec]
    assert str(p) in msg and "'R0' and 'R1'" in msg and "merge them" in msg and "separate them" in msg
    assert ("the same path flown the other way" if reverse else "are identical") in msg


def test_route_sharing_a_stretch_warns_with_its_length(tmp_path):
    # R1 joins R0's line at a quarter of its length, follows it to three quarters, then leaves: the shared
    # stretch is half of R0 (its joining legs cross R0 at large angles and do not count)
    center = (41.0, -93.0)
    ends = aeqd_forward(np.array([41.0, 41.0]), np.array([-95.0, -91.0]), center)
    on_r0 = [aeqd_inverse(*(ends[0] + f * (ends[1] - ends[0])), center) for f in (0.25, 0.75)]
    p = write_routes(tmp_path, [[[41.0, -95.0], [41.0, -91.0]], [[42.0, -95.5], *on_r0, [40.0, -90.5]]], center)
    with pytest.warns(SectorWarning, match=r"'R0' and 'R1' overlap for [\d.]+ nm") as rec:
        sec = load_sector(p)
    (msg,) = [str(r.message) for r in rec]
    assert str(p) in msg and "the same way" in msg and "merge them" in msg
    shared = float(re.search(r"overlap for ([\d.]+) nm", msg).group(1))
    assert shared == pytest.approx(sec.route_length[0] / 2, abs=0.1)
    a0, a1 = map(float, re.search(r"R0 from ([\d.]+) to ([\d.]+) nm", msg).groups())
    assert (a0, a1) == pytest.approx((sec.route_length[0] / 4, 3 * sec.route_length[0] / 4), abs=0.1)


@pytest.mark.parametrize("reverse", [False, True])
def test_route_with_a_waypoint_added_warns(tmp_path, reverse):
    # route 1 = route 0 plus its lat/lon midpoint: 2.2 nm off the straight leg, nearly collinear all along
    w = load_sector("C").waypoints_latlon[0]
    added = [w[0].tolist(), w.mean(0).tolist(), w[1].tolist()]
    p = write_routes(tmp_path, [w.tolist(), added[::-1] if reverse else added])
    with pytest.warns(SectorWarning, match="opposite ways" if reverse else "the same way") as rec:
        sec = load_sector(p)
    shared = float(re.search(r"overlap for ([\d.]+) nm", str(rec[0].message)).group(1))
    assert len(rec) == 1 and shared == pytest.approx(sec.route_length[0], abs=0.2)


def test_sector_figure_command(tmp_path, capsys):
    """python -m atc_torchrl.airspace.figure: a panel per sector (case D: its three) as a PNG; an unknown case
    is one error line and exit 2."""
    from PIL import Image

    from atc_torchrl.airspace.figure import main

    assert main([str(tmp_path / "abc.png")]) == 0 and main([str(tmp_path / "d.png"), "D"]) == 0
    assert main([str(tmp_path / "a.png"), "A"]) == 0
    wide, one = Image.open(tmp_path / "d.png").size, Image.open(tmp_path / "a.png").size
    assert wide[0] > 2.5 * one[0] and Image.open(tmp_path / "abc.png").size == wide  # three panels each
    assert main([str(tmp_path / "e.png"), "E"]) == 2
    assert "unknown case 'E'" in capsys.readouterr().err and not (tmp_path / "e.png").exists()


def test_evaluate_names_the_arguments_of_a_train_preset():
    from atc_torchrl.commands.evaluate_config import EvalConfig

    with pytest.raises(ConfigError, match=r"case=generalist is a train.py preset.*case=generated env.traffic=\[1,3\] "
                                          r"env.features=relative"):
        EvalConfig(policy="rules", case="generalist")
    assert EvalConfig(policy="rules", case="generated").case == "generated"  # a sector name passes
