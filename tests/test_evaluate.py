"""Evaluation entry point: scripted floors and a tiny trained checkpoint end to end, greedy determinism, the
network rebuilt from the checkpoint equals the trained actor, and one clear error (exit code 2) for a bad
checkpoint or argument."""

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type

from atc_torchrl import make_env
from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
from atc_torchrl.evaluation.cli import main
from atc_torchrl.evaluation.rollout import LogitsPolicy

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["env.arrival_min_s=36", "env.arrival_max_s=60"]  # short episodes (~90 steps with 4 aircraft)
FIELDS = {"policy", "case", "aircraft", "episodes", "greedy", "seed", "eval_seed", "score_mean", "score_std",
          "score_median", "los_aircraft_per_episode", "los_pairs_per_episode", "action_fraction",
          "action_counts", "speed_changes_per_aircraft", "agent_steps", "out"}


def _run(argv, capsys) -> tuple[int, dict | None, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    lines = cap.out.strip().splitlines()
    return rc, (json.loads(lines[-1]) if rc == 0 else None), cap.err


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A 1-iteration run of a tiny network (4 aircraft, 4 episode streams, 16 steps)."""
    from atc_torchrl.training.trainer import train

    overrides = ["model.enc_dim=16", "model.hidden_dim=32", "env.aircraft=4", "env.arrival_min_s=36",
                 "env.arrival_max_s=60", "env.compile=false", "collector.parallel_episodes=4", "collector.steps=16",
                 "train.iterations=1", "train.episodes=null", "train.eval_episodes=0", "logger.wandb.enabled=false",
                 "threads=1", "seed=3"]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("config", overrides=overrides), resolve=True)
    run_dir = tmp_path_factory.mktemp("run")
    result = train(cfg, run_dir)
    torch.set_num_threads(1)
    return Path(result["checkpoint"])


def check_against_episodes_csv(r: dict, out: Path) -> list[int]:
    """The summary's score statistics recomputed with numpy from the per-episode scores in episodes.csv;
    the per-episode rates from its other columns."""
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(rows) == r["episodes"] and [int(x["episode"]) for x in rows] == list(range(len(rows)))
    score = np.array([int(x["score"]) for x in rows], dtype=np.float64)
    assert r["score_mean"] == pytest.approx(np.mean(score), abs=5e-5)
    assert r["score_std"] == pytest.approx(np.std(score, ddof=1), abs=5e-5)
    assert r["score_median"] == pytest.approx(np.median(score), abs=1e-9)
    for key in ("los_aircraft", "los_pairs"):
        assert r[f"{key}_per_episode"] == pytest.approx(np.mean([int(x[key]) for x in rows]), abs=5e-5), key
    assert all(int(x["aircraft"]) == r["aircraft"] for x in rows)
    return sorted(score.astype(int).tolist())


def test_summary_statistics_match_numpy(tmp_path, capsys):
    """Mean, sample std (ddof=1) and median of an even number of episodes whose two middle scores differ
    (the median is their mean, not the lower one)."""
    out = tmp_path / "random"
    rc, r, _ = _run(["policy=random", "aircraft=4", "episodes=6", "num_envs=2", "seed=3", *SHORT, f"out={out}",
                     "progress=false"], capsys)
    assert rc == 0 and r["episodes"] == 6
    scores = check_against_episodes_csv(r, out)
    assert scores[2] != scores[3], scores  # the test needs a median between two different scores
    assert len(set(scores)) > 1 and r["score_std"] > 0


def test_hold_policy(tmp_path, capsys):
    out = tmp_path / "hold"
    rc, r, _ = _run(["policy=hold", "aircraft=4", "episodes=6", "num_envs=3", *SHORT, f"out={out}",
                     "progress=false"], capsys)
    assert rc == 0 and FIELDS <= set(r)
    assert r["policy"] == "hold" and r["episodes"] == 6 and r["aircraft"] == 4 and r["greedy"] is None
    assert r["action_fraction"] == {"decelerate": 0.0, "hold": 1.0, "accelerate": 0.0}
    assert r["speed_changes_per_aircraft"] == 0.0 and r["agent_steps"] == r["action_counts"]["hold"] > 0
    assert 0 <= r["score_mean"] <= 4 and r["los_pairs_per_episode"] >= 0
    assert json.loads((out / "result.json").read_text()) == r
    assert len((out / "episodes.csv").read_text().splitlines()) == 1 + 6
    check_against_episodes_csv(r, out)


def test_checkpoint_greedy_is_deterministic(checkpoint, tmp_path, capsys):
    base = [f"checkpoint={checkpoint}", "episodes=4", "num_envs=4", "seed=11", "progress=false"]
    rc, a, _ = _run([*base, f"out={tmp_path / 'a'}"], capsys)
    assert rc == 0 and FIELDS <= set(a)
    assert a["policy"] == "checkpoint" and a["model"] == "d2mav_a" and a["greedy"] is True
    assert a["aircraft"] == 4 and a["case"] == "A" and a["trained_iterations"] == 1  # the checkpoint's env
    assert abs(sum(a["action_fraction"].values()) - 1) < 1e-3
    rc, b, _ = _run([*base, f"out={tmp_path / 'b'}"], capsys)
    assert rc == 0
    same = ("score_mean", "score_std", "los_aircraft_per_episode", "los_pairs_per_episode", "action_counts",
            "agent_steps", "eval_seed")
    assert {k: a[k] for k in same} == {k: b[k] for k in same}
    assert (tmp_path / "a" / "episodes.csv").read_text() == (tmp_path / "b" / "episodes.csv").read_text()
    check_against_episodes_csv(a, tmp_path / "a")
    # The default directory is <run dir>/eval/<case>_<aircraft>/; overrides apply on top of the checkpoint's env.
    rc, c, _ = _run([f"checkpoint={checkpoint}", "episodes=2", "num_envs=2", "aircraft=3", "greedy=false",
                     "progress=false"], capsys)
    assert rc == 0 and c["aircraft"] == 3 and c["greedy"] is False
    assert Path(c["out"]) == checkpoint.parent.parent / "eval" / "A_3_sampled"
    assert (Path(c["out"]) / "result.json").is_file()


def test_rebuilt_network_matches_trained_actor(checkpoint):
    """The policy loads the actor's weights from the ClipPPOLoss state and acts as torchrl's deterministic
    actor would (argmax of the logits) on every active slot."""
    from atc_torchrl.training.trainer import Trainer

    payload = load_checkpoint(checkpoint)
    net, cfg = network_from_checkpoint(payload, checkpoint)
    policy = LogitsPolicy(net)
    trainer = Trainer(cfg, checkpoint.parent.parent / "rebuilt")
    trainer.loss.load_state_dict(payload["loss"])
    trainer.close()
    actor = trainer.actor
    trained = dict(actor.named_parameters())
    for name, p in policy.net.named_parameters():  # every weight of the rebuilt net is the trained one
        (match,) = [v for k, v in trained.items() if k == name or k.endswith("." + name)]
        assert torch.equal(p, match), name
    env = make_env("A", num_envs=3, aircraft=4, seed=5, arrival_min_s=36, arrival_max_s=60)
    td = env.reset()
    for _ in range(12):  # into the episode, where several aircraft with intruders are active
        td = env.step_and_maybe_reset(policy(td))[1]
    mask = td.get(("agents", "mask"))
    assert mask.any()
    with torch.no_grad(), set_exploration_type(ExplorationType.MODE):
        ref = actor(td.clone()).get(("agents", "action"))
        ours = policy(td.clone()).get(("agents", "action"))
    assert torch.equal(ref[mask], ours[mask])


def test_argument_errors(capsys, tmp_path):
    for argv, needle in (
        (["policy=hold", "episods=3"], "episods"),
        (["policy=hold", "episodes=0"], "episodes"),
        (["policy=greedy"], "policy"),
        ([], "give either checkpoint"),
        (["policy=hold", "greedy=maybe"], "greedy"),
        (["policy=hold", "env.aircraft_typo=3", "episodes=1", f"out={tmp_path}"], "aircraft_typo"),
        (["checkpoint"], "checkpoint"),
        ([f"checkpoint={tmp_path / 'nope.pt'}"], "no such file"),
    ):
        rc, _, err = _run(argv, capsys)
        assert rc == 2, argv
        assert err.strip().splitlines()[-1].startswith("error: ") and needle in err, (argv, err)
        assert "Traceback" not in err and "evaluating" not in err, (argv, err)  # fails before any work


def test_corrupt_checkpoint_exit_code(tmp_path, capsys, monkeypatch):
    """A file of random bytes: exit code 2 and one `error: checkpoint ... corrupt` line, nothing on stdout (here
    in-process; tests/test_faults.py runs `python -m atc_torchrl.evaluate` on a bad checkpoint for real)."""
    bad = tmp_path / "last.pt"
    bad.write_bytes(os.urandom(2048))
    monkeypatch.chdir(tmp_path)
    rc = main([f"checkpoint={bad}"])
    out, err = capsys.readouterr()
    assert rc == 2, err
    assert err.strip().splitlines()[-1].startswith("error: checkpoint") and "corrupt" in err
    assert "Traceback" not in err and out == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]  # nothing written


def test_checkpoint_in_worker_processes(checkpoint, tmp_path, capsys):
    """workers=2: the episodes are shared by two spawned processes (the way BlueSky evaluations scale)."""
    rc, r, _ = _run([f"checkpoint={checkpoint}", "episodes=5", "workers=2", "greedy=false", *SHORT,
                     f"out={tmp_path / 'w'}", "progress=false"], capsys)
    assert rc == 0 and r["episodes"] == 5 and r["workers"] == 2
    assert sum(r["action_counts"].values()) == r["agent_steps"] > 0
    assert len((tmp_path / "w" / "episodes.csv").read_text().splitlines()) == 1 + 5
    check_against_episodes_csv(r, tmp_path / "w")  # the two workers' episodes, gathered
