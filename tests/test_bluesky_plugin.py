"""The BlueSky plugin (atc_torchrl/bluesky_plugin): found by BlueSky's own plugin loader, it flies a short
scenario of ours headless, gives the advisories and prints the scores; the episode is the one `evaluate
simulator=bluesky` flies, statistic for statistic; RESO D2MAVA runs as BlueSky's resolution method.

A small sector (two 25 nm routes crossing halfway, 4 aircraft a few steps apart) keeps each flight to ~25
decision steps. CI installs BlueSky (ATC_REQUIRE_BLUESKY=1): there a missing BlueSky fails instead of skipping.
"""

from __future__ import annotations

import json
import os

import pytest

try:
    import bluesky  # noqa: F401
except ImportError:
    if os.environ.get("ATC_REQUIRE_BLUESKY") == "1":
        raise
    pytest.skip('BlueSky not installed (pip install -e ".[bluesky]")', allow_module_level=True)

pytestmark = [pytest.mark.filterwarnings("ignore:env.traffic"),  # the small sector's demand (TrafficWarning)
              pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")]  # BlueSky's MVP, a 0/0
POLICY = "policies/d2mav_a_case_A_seed0.pt"
CROSS = """name: cross
routes:
  - {name: EW, waypoints: [[41.0, -95.33], [41.0, -95.05], [41.0, -94.77]]}
  - {name: SN, waypoints: [[40.79, -95.05], [41.21, -95.05]]}
"""
SHORT = dict(aircraft=4, arrival_min_s=36.0, arrival_max_s=60.0)  # 3..5 steps apart: 3.6..6 nm
SAME = ("score", "los_aircraft", "los_pairs", "speed_changes", "steps", "departed", "delay_ds", "tas_change_dkt",
        "bluesky_los_pairs", "bluesky_los_aircraft")


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    from atc_torchrl.bluesky_plugin.scenario import write_episodes

    tmp = tmp_path_factory.mktemp("plugin")
    (tmp / "cross.yaml").write_text(CROSS)
    (path,) = write_episodes(POLICY, tmp, 1, case=str(tmp / "cross.yaml"), **SHORT)
    return path, str(tmp / "cross.yaml")


def run(capsys, *argv) -> dict:
    from atc_torchrl.bluesky_plugin.__main__ import main

    assert main(["run", *map(str, argv)]) == 0
    out, err = capsys.readouterr()
    assert "safe" in err and "BlueSky CD" in err  # the table, as evaluate prints it
    return json.loads(out.strip().splitlines()[-1])


def test_plugin_flies_the_episode_evaluate_flies(scenario, capsys, monkeypatch):
    from bluesky.core.plugin import Plugin

    from atc_torchrl.bluesky_plugin.live import LiveSim
    from atc_torchrl.bluesky_plugin.scenario import policy_env
    from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
    from atc_torchrl.evaluation.evaluate import evaluate_policy, mode_policy

    scenario, sector = scenario
    monkeypatch.setattr("atc_torchrl.bluesky_plugin.episode.SLOTS", 2)  # the slots double mid-episode
    sent = []
    original = LiveSim.run
    monkeypatch.setattr(LiveSim, "run", lambda self, cmds, record=False: (sent.extend(cmds), original(self, cmds)))
    text = open(scenario).read()
    assert ">PLUGIN ATCTORCHRL" in text and ">ATCTORCHRL POLICY" in text and ">SPD" not in text
    result = run(capsys, scenario)
    assert "ATCTORCHRL" in Plugin.loaded_plugins  # BlueSky's loader found and loaded it (the file's PLUGIN line)
    (ep,) = result["episodes_detail"]
    assert ep["finished"] and ep["aircraft"] == 4 and ep["departed"] == 4
    spd = [c for c in sent if c.startswith("SPD ")]
    assert len(spd) == sum(ep["actions"]) > 0  # a SPD to every aircraft at every decision
    assert sum(c.startswith("DEL ") for c in sent) == 4  # each at its goal (or its LOS), as the env deletes
    # The same episode through the BlueSky backend: the same statistics (the advisories, the flight, the LOS).
    fields, seed = policy_env(POLICY, case=sector, **SHORT)
    net, _ = network_from_checkpoint(load_checkpoint(POLICY), POLICY)
    _, raw = evaluate_policy(mode_policy(net, "greedy", seed), {**fields, "simulator": "bluesky"}, 1, 1, seed,
                             progress=False)
    assert {k: ep[k] for k in SAME} == {k: raw[k][0] for k in SAME}
    assert ep["speed_manoeuvres"] == raw["speed_manoeuvres"][0]


def test_reso_d2mava_beside_mvp(scenario, capsys, monkeypatch):
    from bluesky.traffic.asas import ConflictResolution

    from atc_torchrl.bluesky_plugin import resolution
    from atc_torchrl.bluesky_plugin.controller import CONTROLLER

    scenario, _ = scenario
    asked = []
    speeds = CONTROLLER.resolution_speeds
    monkeypatch.setattr(CONTROLLER, "resolution_speeds", lambda own: (asked.append(own.ntraf), speeds(own))[1])
    reso = run(capsys, scenario, "--reso", "D2MAVA")["episodes_detail"][0]
    assert ConflictResolution.selected() is resolution.D2MAVA  # RESO D2MAVA, selected by BlueSky's own command
    assert asked  # BlueSky's CD found conflicts and asked the policy for speeds
    mvp = run(capsys, scenario, "--reso", "MVP")["episodes_detail"][0]
    assert mvp["finished"] and mvp["speed_changes"] == 0  # the plugin only scores while MVP flies them
    assert reso["finished"] and sum(reso["actions"]) > 0 and CONTROLLER.case is None  # switched off after a run


def test_install_and_the_routes_of_the_traffic(tmp_path):
    """`install` puts the plugin file where BlueSky's scan looks; SECTOR without a case takes the flight plans."""
    from types import SimpleNamespace

    from atc_torchrl.airspace import load_sector
    from atc_torchrl.bluesky_plugin import PLUGIN_FILE
    from atc_torchrl.bluesky_plugin.__main__ import install
    from atc_torchrl.bluesky_plugin.live import sector_from_traffic

    assert install(str(tmp_path)).read_text() == PLUGIN_FILE.read_text()
    assert (tmp_path / "plugins" / "atctorchrl.py").is_file()
    plan = [SimpleNamespace(wplat=[41.0, 41.0], wplon=[-95.05, -94.6]), SimpleNamespace(wplat=[41.33], wplon=[-95.05])]
    traf = SimpleNamespace(id=["A", "B", "C"], lat=[41.0, 40.67, 41.0], lon=[-95.5, -95.05, -95.3], alt=[7620.0] * 3,
                           ap=SimpleNamespace(route=[plan[0], plan[1], plan[0]]))  # C flies A's flight plan
    sector = load_sector(sector_from_traffic(traf))
    assert sector.num_routes == 2 and sector.flight_level == 250 and len(sector.crossings) == 1
