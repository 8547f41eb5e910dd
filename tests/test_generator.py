"""The sector generator: determinism, validity over many seeds, the variety of a sample, the round trip through
a sector file, and the generated case names."""

import warnings

import numpy as np
import pytest
import yaml

from atc_torchrl.airspace import case_names, generate_sector, load_sector, resolve_case, sector_dict
from atc_torchrl.airspace.generator import main
from atc_torchrl.airspace.validity import layout_problems
from atc_torchrl.airspace.sector import Sector, SectorWarning
from atc_torchrl.errors import ConfigError

SEEDS = range(64)  # the training pool (the held-out seeds: their own test); 200 seeds measured valid too


@pytest.fixture(scope="module")
def sectors():
    return [generate_sector(s) for s in SEEDS]  # cached per seed: the case-name tests below reuse them


def same_geometry(a, b):
    return (a.route_names == b.route_names and a.center == b.center
            and all(np.array_equal(x, y) for x, y in zip(a.waypoints_latlon, b.waypoints_latlon)))


def test_same_seed_same_sector_and_seeds_differ():
    a, b = generate_sector.__wrapped__(7), generate_sector.__wrapped__(7)  # uncached: built twice
    assert a is not b and same_geometry(a, b) and a.name == "gen-7"
    assert [vars(c) for c in a.crossings] == [vars(c) for c in b.crossings] and a.shared == b.shared
    assert not same_geometry(a, generate_sector(8))
    assert generate_sector(7) is generate_sector(7)  # lru_cache
    with pytest.raises(ValueError, match="non-negative integer"):
        generate_sector(-1)


def min_gap(s):
    s = np.unique(np.round(s, 6))  # several routes crossing at one place count once
    return np.diff(s).min() if len(s) > 1 else np.inf


def polyline_distance(pts, xy):
    """Distance of each point [N, 2] to polyline xy [P, 2]."""
    a, b = xy[:-1][None], xy[1:][None]
    v = b - a
    t = np.clip(((pts[:, None] - a) * v).sum(-1) / (v * v).sum(-1), 0, 1)
    return np.linalg.norm(pts[:, None] - a - t[..., None] * v, axis=-1).min(1)


def samples(xy, step=2.0):
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    s = np.arange(0.0, cum[-1], step)
    return np.stack([np.interp(s, cum, xy[:, 0]), np.interp(s, cum, xy[:, 1])], axis=1)


def test_every_sector_of_the_training_pool_is_valid(sectors):
    for sec in sectors:
        assert 2 <= sec.num_routes <= 6 and not layout_problems(sec), sec.name
        assert ((sec.route_length >= 100) & (sec.route_length <= 300)).all(), sec.name
        on = [[] for _ in range(sec.num_routes)]
        for c in sec.crossings:
            assert 10 <= c.angle_deg <= 170 and min(c.s_a, c.s_b) >= 20, (sec.name, c)
            on[c.route_a].append(c.s_a)
            on[c.route_b].append(c.s_b)
        assert all(min_gap(s) >= 10 for s in on), sec.name
        assert sorted(r for st in sec.streams for r in st) == list(range(sec.num_routes))
        for sh in sec.shared:
            assert sh.b1 - sh.b0 == pytest.approx(sh.length, abs=1e-6) and sh.length >= 10
        # routes that neither cross nor share stay >= 8 nm apart all along (opposing parallels included)
        touching = {(c.route_a, c.route_b) for c in sec.crossings} | {(s.route_a, s.route_b) for s in sec.shared}
        for a in range(sec.num_routes):
            for b in range(a + 1, sec.num_routes):
                if (a, b) not in touching:
                    xa, xb = sec.waypoints_xy[a], sec.waypoints_xy[b]
                    assert polyline_distance(samples(xa), xb).min() >= 8 - 1e-6, (sec.name, a, b)


def test_held_out_seeds_are_valid_and_load_without_warnings():
    for seed in range(100000, 100008):
        sec = generate_sector(seed)
        assert sec.name == f"gen-{seed}" and not layout_problems(sec)
        with warnings.catch_warnings():
            warnings.simplefilter("error", SectorWarning)
            assert same_geometry(Sector.from_dict(sector_dict(sec)), sec)


def opposing_parallel(sec):
    """Two routes with legs flown opposite ways, parallel, 8 to 20 nm apart."""
    for a in range(sec.num_routes):
        for b in range(a + 1, sec.num_routes):
            xa, xb = sec.waypoints_xy[a], sec.waypoints_xy[b]
            da, db = np.diff(xa, axis=0), np.diff(xb, axis=0)
            cos = (da / np.linalg.norm(da, axis=1)[:, None]) @ (db / np.linalg.norm(db, axis=1)[:, None]).T
            if (cos < -0.9999).any() and 8 - 1e-6 <= polyline_distance(samples(xa), xb).min() <= 20:
                return True
    return False


def test_a_sample_of_20_seeds_has_every_structure(sectors):
    sample = sectors[:20]
    angles = [c.angle_deg for sec in sample for c in sec.crossings]
    assert any(sh.a0 > 0 and sh.b0 > 0 for sec in sample for sh in sec.shared)  # merges
    assert any(len(st) > 1 for sec in sample for st in sec.streams)  # diverges
    assert any(opposing_parallel(sec) for sec in sample)
    assert min(angles) < 30 and max(angles) > 150 and any(80 < a < 100 for a in angles)
    assert any(len(xy) >= 3 for sec in sample for xy in sec.waypoints_xy)  # multi-leg routes
    assert {sec.num_routes for sec in sample} >= {2, 6}


@pytest.mark.parametrize("seed", [1, 3, 100003])
def test_sector_file_round_trip(tmp_path, seed):
    sec = generate_sector(seed)
    path = tmp_path / "gen.yaml"
    path.write_text(yaml.safe_dump(sector_dict(sec), sort_keys=False))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SectorWarning)
        back = load_sector(path)
    assert same_geometry(back, sec) and back.name == sec.name
    assert all(np.array_equal(x, y) for x, y in zip(back.waypoints_xy, sec.waypoints_xy))
    assert [vars(c) for c in back.crossings] == [vars(c) for c in sec.crossings]
    assert back.shared == sec.shared and back.streams == sec.streams


def test_cli_prints_the_summary_and_writes_the_file(tmp_path, capsys):
    out = tmp_path / "s3.yaml"
    assert main(["3", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("gen-3: ") and "shared" in text and str(out) in text
    assert same_geometry(load_sector(out), generate_sector(3))
    assert main(["abc"]) == 2 and "usage" in capsys.readouterr().err


def test_generated_case_names(sectors):
    assert "generated" in case_names()
    pool = resolve_case("generated")
    assert [s.name for s in pool] == [f"gen-{i}" for i in range(64)] and pool[5] is sectors[5]
    assert [s.name for s in resolve_case("generated:12")] == ["gen-12"]
    assert [s.name for s in resolve_case(" Generated:3-6 ")] == ["gen-3", "gen-4", "gen-5", "gen-6"]
    assert load_sector("generated:7") is sectors[7]


@pytest.mark.parametrize("spec,match", [
    ("generated:abc", "'abc' is not a seed or a seed range; give generated, generated:N or generated:N-M"),
    ("generated:", "is not a seed"),
    ("generated:-3", "is not a seed"),
    ("generated:9-2", r"starts after it ends \(9 > 2\); write generated:2-9"),
    ("generated:0-5000", "5001 sectors; at most 1024"),
])
def test_bad_generated_specs_are_one_line_config_errors(spec, match):
    with pytest.raises(ConfigError, match=match) as e:
        resolve_case(spec)
    assert "\n" not in str(e.value)


def test_a_pool_is_not_one_sector():
    with pytest.raises(ConfigError, match="pool of 64 generated sectors.*resolve_case"):
        load_sector("generated")
