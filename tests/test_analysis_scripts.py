"""The study's analysis scripts (scripts/): paired score differences, the attention coverage of the
N-closest baselines, each sector's rolling curve."""

import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _eval_folder(path: Path, scores: dict, seed=7):
    path.mkdir()
    with open(path / "episodes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["mode", "episode", "score"])
        for mode, values in scores.items():
            w.writerows([mode, i, v] for i, v in enumerate(values))
    (path / "result.json").write_text(json.dumps({"case": "B", "aircraft": 30, "eval_seed": seed,
                                                  "simulator": "vector"}))
    return path


def test_paired_scores_pairs_the_episodes_and_refuses_other_episodes(tmp_path):
    ref = _eval_folder(tmp_path / "ref", {"greedy": [30, 30, 29, 30]})
    other = _eval_folder(tmp_path / "other", {"greedy": [30, 28, 29, 29]})
    run = [sys.executable, str(ROOT / "scripts" / "paired_scores.py"), str(ref)]
    out = subprocess.run([*run, str(other)], capture_output=True, text=True, check=True).stdout
    # differences 0, 2, 0, 1: mean 0.75, SE = std / sqrt(4) = 0.957 / 2
    assert "| other | greedy | +0.750 +- 0.479 | 4 | 1 / 4 |" in out
    elsewhere = _eval_folder(tmp_path / "elsewhere", {"greedy": [30, 30, 30, 30]}, seed=8)
    bad = subprocess.run([*run, str(elsewhere)], capture_output=True, text=True)
    assert bad.returncode != 0 and "other episodes than" in bad.stderr


def test_coverage_is_complete_when_no_aircraft_has_more_intruders_than_n():
    from atc_torchrl.models.attention import D2MAVANet

    cov_mod = _script("intruder_coverage")
    torch.manual_seed(0)
    net = D2MAVANet()
    own, intruders = torch.rand(64, 5), torch.rand(64, 8, 7)
    counts = torch.randint(0, 9, (64,))
    mask = torch.arange(8) < counts.unsqueeze(-1)
    intruders = intruders * mask.unsqueeze(-1)
    small = cov_mod.Coverage(n=8)  # N as large as the width: every intruder is kept
    eta, _ = net.attention(net.own_encoder(own), intruders, mask)
    small.record(eta, own, intruders, mask)
    r = small.report()
    assert r["mass_time_all"] == pytest.approx(1.0) and r["mass_distance_all"] == pytest.approx(1.0)
    assert r["share_over_n"] == 0 and r["agent_steps"] == 64
    tight = cov_mod.Coverage(n=1)  # one kept: its mass is the weight of the nearest, below 1 with company
    tight.record(eta, own, intruders, mask)
    t = tight.report()
    assert t["mass_distance_all"] == pytest.approx(t["nearest_weight"]) and t["mass_distance_over_n"] < 1
    assert t["share_over_n"] == pytest.approx(float((counts > 1).float().mean()))


def test_coverage_records_the_attention_a_shipped_policy_plays_with():
    """measure() wraps the network so that each summary's own weights are recorded (attention computed once):
    one fresh episode of the shipped case-A policy, every active agent-step with an intruder counted."""
    cov_mod = _script("intruder_coverage")
    r = cov_mod.measure(str(ROOT / "policies" / "d2mav_a_case_A_seed0.pt"), episodes=1, n=5, num_envs=1)
    assert r["case"] == "A" and r["agent_steps"] > 0 and 0 < r["top_weight"] <= 1
    assert 0 < r["mass_distance_all"] <= 1 + 1e-6 and r["intruders_mean"] > 0


def test_sector_curves_draws_a_case_d_run(tmp_path, monkeypatch, capsys):
    """In this process (the script's main reads sys.argv): a PNG of the run's curves; a folder without a run's
    CSV scalars stops with a message naming what is missing."""
    curves = _script("sector_curves")
    scalars = tmp_path / "run" / "csv" / "run" / "scalars"
    scalars.mkdir(parents=True)
    for name, values in {"episodes": [10, 20, 30], "score_rolling": [28, 29, 30],
                         "score_rolling_A": ["nan", 25, 30], "score_rolling_B": [29, 29.5, 30],
                         "score_rolling_C": [30, 30, 30]}.items():
        (scalars / f"{name}.csv").write_text("".join(f"{i},{v}\n" for i, v in enumerate(values)))
    png = tmp_path / "sectors.png"
    monkeypatch.setattr(sys, "argv", ["sector_curves.py", str(tmp_path / "run"), "--out", str(png)])
    curves.main()
    assert png.stat().st_size > 1000 and capsys.readouterr().out.strip() == str(png)
    monkeypatch.setattr(sys, "argv", ["sector_curves.py", str(tmp_path), "--out", str(png)])
    with pytest.raises(SystemExit, match=r"no csv/\*/scalars/episodes.csv"):
        curves.main()


def test_screen_policy_prints_each_mode_of_a_cell(tmp_path, capsys):
    found = _script("screen_policy").screen("hold", 2, tmp_path, aircraft=4, cells={"A, B, C 1x": ("D", 1)})
    line = capsys.readouterr().out.strip()
    assert list(found) == ["A, B, C 1x"] and " scripted " in line and " man.  0.00" in line  # hold: no manoeuvre
    assert (tmp_path / "hold" / "ABC_1x" / "result.json").is_file()
