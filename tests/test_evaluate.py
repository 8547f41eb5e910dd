"""Evaluation entry point: scripted floors and a tiny trained checkpoint end to end, both modes side by side on
the same episodes (each as it plays alone, deterministic), the network rebuilt from the checkpoint equals the
trained actor, and one clear error (exit code 2) for a bad checkpoint or argument."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from atc_torchrl import make_env
from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
from atc_torchrl.commands.evaluate import main
from atc_torchrl.evaluation.metrics import KEYS
from atc_torchrl.evaluation.rollout import LogitsPolicy
from atc_torchrl.utils.seeding import derive_seed

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["env.arrival_min_s=36", "env.arrival_max_s=60"]  # short episodes (~90 steps with 4 aircraft)
FIELDS = {"policy", "case", "aircraft", "episodes", "modes", "seed", "eval_seed", "simulator", "out"}
SUMMARY = {"episodes", "eval_seed", "score_mean", "score_std", "score_median", "los_aircraft_per_episode",
           "los_pairs_per_episode", "action_fraction", "action_counts", "speed_changes_per_aircraft", "agent_steps",
           *KEYS}


def _run(argv, capsys) -> tuple[int, dict | None, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    lines = cap.out.strip().splitlines()
    return rc, (json.loads(lines[-1]) if rc == 0 else None), cap.err


@pytest.fixture
def checkpoint(tiny_checkpoint):
    """The test run's one tiny trained checkpoint (tests/conftest.py: a 1-iteration run of a tiny network, case A,
    4 aircraft), read-only: the tests that write beside it take `tiny_run`, a private copy."""
    return tiny_checkpoint


def check_against_episodes_csv(r: dict, out: Path) -> dict[str, list[int]]:
    """Each mode's summary score statistics recomputed with numpy from its per-episode scores in episodes.csv
    (a row per mode and episode); the per-episode rates from its other columns. -> {mode: sorted scores}"""
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert [x["mode"] for x in rows] == [m for m in r["modes"] for _ in range(r["episodes"])]
    scores = {}
    for mode in r["modes"]:
        s, mine = r[mode], [x for x in rows if x["mode"] == mode]
        assert len(mine) == s["episodes"] == r["episodes"]
        assert [int(x["episode"]) for x in mine] == list(range(len(mine)))
        score = np.array([int(x["score"]) for x in mine], dtype=np.float64)
        assert s["score_mean"] == pytest.approx(np.mean(score), abs=5e-5)
        assert s["score_std"] == pytest.approx(np.std(score, ddof=1), abs=5e-5)
        assert s["score_median"] == pytest.approx(np.median(score), abs=1e-9)
        if s.get("speed_manoeuvres_per_aircraft") is not None:
            total = sum(int(x["speed_manoeuvres"]) for x in mine)
            assert s["speed_manoeuvres_per_aircraft"] == pytest.approx(total / (len(mine) * r["aircraft"]), abs=5e-5)
        for key in ("los_aircraft", "los_pairs"):
            assert s[f"{key}_per_episode"] == pytest.approx(np.mean([int(x[key]) for x in mine]), abs=5e-5), key
        assert all(int(x["aircraft"]) == r["aircraft"] for x in mine)
        scores[mode] = sorted(score.astype(int).tolist())
    return scores


def test_summary_statistics_match_numpy(tmp_path, capsys):
    """Mean, sample std (ddof=1) and median of an even number of episodes whose two middle scores differ
    (the median is their mean, not the lower one)."""
    out = tmp_path / "random"
    rc, r, _ = _run(["policy=random", "aircraft=4", "episodes=6", "num_envs=2", "seed=3", *SHORT, f"out={out}",
                     "progress=false"], capsys)
    assert rc == 0 and r["episodes"] == 6 and r["modes"] == ["scripted"]  # a scripted policy has one mode
    scores = check_against_episodes_csv(r, out)["scripted"]
    assert scores[2] != scores[3], scores  # the test needs a median between two different scores
    assert len(set(scores)) > 1 and r["scripted"]["score_std"] > 0


def test_hold_policy(tmp_path, capsys):
    out = tmp_path / "hold"
    rc, r, _ = _run(["policy=hold", "aircraft=4", "episodes=6", "num_envs=3", *SHORT, f"out={out}",
                     "progress=false"], capsys)
    assert rc == 0 and FIELDS <= set(r) and r["modes"] == ["scripted"] and SUMMARY <= set(r["scripted"])
    assert "greedy" not in r and "sampled" not in r
    assert r["policy"] == "hold" and r["episodes"] == 6 and r["aircraft"] == 4
    s = r["scripted"]
    assert s["action_fraction"] == {"decelerate": 0.0, "hold": 1.0, "accelerate": 0.0}
    assert s["speed_changes_per_aircraft"] == 0.0 and s["agent_steps"] == s["action_counts"]["hold"] > 0
    assert s["speed_manoeuvres_per_aircraft"] == 0.0
    assert 0 <= s["score_mean"] <= 4 and s["los_pairs_per_episode"] >= 0
    assert json.loads((out / "result.json").read_text()) == r
    assert len((out / "episodes.csv").read_text().splitlines()) == 1 + 6
    check_against_episodes_csv(r, out)


def test_checkpoint_both_modes_side_by_side_on_the_same_episodes(tiny_run, tmp_path, capsys):
    """The default plays greedy and sampled on the same fresh episodes (one eval seed): the table has a column
    for each, result.json a summary for each, episodes.csv a row per mode and episode; each mode's numbers
    are the ones it gives alone (mode=greedy / mode=sampled), and a second run gives the same numbers."""
    checkpoint = tiny_run  # the default out= folders below are beside it
    base = [f"checkpoint={checkpoint}", "episodes=4", "num_envs=4", "seed=11", "progress=false"]
    rc, a, err = _run([*base, f"out={tmp_path / 'a'}"], capsys)
    assert rc == 0 and FIELDS <= set(a) and a["modes"] == ["greedy", "sampled"], err
    assert a["policy"] == "checkpoint" and a["model"] == "d2mav_a"
    assert a["aircraft"] == 4 and a["case"] == "A" and a["trained_iterations"] == 1  # the checkpoint's env
    g, s = a["greedy"], a["sampled"]
    assert SUMMARY <= set(g) and SUMMARY <= set(s)
    assert g["eval_seed"] == s["eval_seed"] == a["eval_seed"] == derive_seed(11, "eval")  # the same episodes
    for x in (g, s):
        assert abs(sum(x["action_fraction"].values()) - 1) < 1e-3
    assert g["action_counts"] != s["action_counts"]  # two policies did play
    assert json.loads((tmp_path / "a" / "result.json").read_text()) == a
    check_against_episodes_csv(a, tmp_path / "a")
    # the table: a header with the two modes, then each row with the greedy value and the sampled value
    lines = err.replace("\r", "\n").splitlines()
    (header,) = [ln for ln in lines if ln.split() == ["greedy", "sampled"]]
    (score,) = [ln for ln in lines if ln.lstrip().startswith("score ") and "+-" in ln]
    cols = [header.index("greedy"), header.index("sampled")]
    assert score[cols[0]:cols[1]].strip() == f"{g['score_mean']:.3f} +- {g['score_std']:.3f}", (header, score)
    assert score[cols[1]:].strip() == f"{s['score_mean']:.3f} +- {s['score_std']:.3f}", (header, score)

    # each mode alone, in another run: the numbers it has beside the other (so both are deterministic too)
    same = ("score_mean", "score_std", "los_aircraft_per_episode", "los_pairs_per_episode", "action_counts",
            "agent_steps", "eval_seed")
    rows = (tmp_path / "a" / "episodes.csv").read_text().splitlines()
    for mode in ("greedy", "sampled"):
        rc, one, _ = _run([*base, f"mode={mode}", f"out={tmp_path / mode}"], capsys)
        assert rc == 0 and one["modes"] == [mode] and sorted(set(one) & {"greedy", "sampled"}) == [mode]
        assert {k: one[mode][k] for k in same} == {k: a[mode][k] for k in same}, mode
        alone = (tmp_path / mode / "episodes.csv").read_text().splitlines()
        assert alone == [rows[0], *(r for r in rows if r.startswith(mode + ","))], mode

    # Default folders: <run dir>/eval/<case>_<aircraft>/ for both modes, _sampled for one (greedy=false, the old
    # spelling, still works); overrides apply on top of the checkpoint's env.
    short = [f"checkpoint={checkpoint}", "episodes=2", "num_envs=2", "aircraft=3", "progress=false"]
    rc, c, err = _run([*short, "greedy=false"], capsys)
    assert rc == 0 and c["aircraft"] == 3 and c["modes"] == ["sampled"] and "greedy" not in c
    assert "greedy=false is deprecated: it means mode=sampled" in err
    assert Path(c["out"]) == checkpoint.parent.parent / "eval" / "A_3_sampled"
    rc, d, _ = _run(short, capsys)
    assert rc == 0 and Path(d["out"]) == checkpoint.parent.parent / "eval" / "A_3"
    assert (Path(c["out"]) / "result.json").is_file() and (Path(d["out"]) / "result.json").is_file()


def test_rebuilt_network_matches_trained_actor(checkpoint, tmp_path):
    """The policy loads the actor's weights from the ClipPPOLoss state and acts as torchrl's deterministic
    actor would (argmax of the logits) on every active slot."""
    from atc_torchrl.training.trainer import Trainer

    payload = load_checkpoint(checkpoint)
    net, cfg = network_from_checkpoint(payload, checkpoint)
    policy = LogitsPolicy(net)
    trainer = Trainer(cfg, tmp_path / "rebuilt")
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
        (["policy=hold", "mode=fast"], "mode = 'fast': choose one of ['both', 'greedy', 'sampled']"),
        (["policy=hold", "mode=sampled"], "mode=sampled: the scripted policy hold has one mode only"),
        (["policy=random", "greedy=true"], "greedy=true: the scripted policy random has one mode only"),
        ([f"checkpoint={tmp_path / 'a.pt'}", "greedy=true", "mode=sampled"], "greedy=true and mode=sampled disagree"),
        (["policy=hold", "env.aircraft_typo=3", "episodes=1", f"out={tmp_path}"], "aircraft_typo"),
        (["checkpoint"], "checkpoint"),
        ([f"checkpoint={tmp_path / 'nope.pt'}"], "no such file"),
    ):
        rc, _, err = _run(argv, capsys)
        assert rc == 2, argv
        assert err.strip().splitlines()[-1].startswith("error: ") and needle in err, (argv, err)
        assert "Traceback" not in err and "evaluating" not in err, (argv, err)  # fails before any work


def test_corrupt_checkpoint_exit_code(tmp_path):
    """A file of random bytes, `python -m atc_torchrl evaluate` as a user runs it (the command's one real process
    here): exit code 2 and one `error: checkpoint ... corrupt` line, nothing else on stderr (no import-time
    warning or banner), nothing on stdout, nothing written."""
    bad = tmp_path / "last.pt"
    bad.write_bytes(os.urandom(2048))
    r = subprocess.run([sys.executable, "-m", "atc_torchrl", "evaluate", f"checkpoint={bad}"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert (r.returncode, r.stdout) == (2, ""), r.stderr[-2000:]
    assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("error: checkpoint") and "corrupt" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]  # nothing written


def test_checkpoint_in_worker_processes(checkpoint, tmp_path, capsys):
    """workers=2: the episodes are shared by two spawned processes (the way BlueSky evaluations scale)."""
    rc, r, _ = _run([f"checkpoint={checkpoint}", "episodes=5", "workers=2", "mode=sampled", *SHORT,
                     f"out={tmp_path / 'w'}", "progress=false"], capsys)
    assert rc == 0 and r["episodes"] == 5 and r["modes"] == ["sampled"] and r["sampled"]["workers"] == 2
    assert sum(r["sampled"]["action_counts"].values()) == r["sampled"]["agent_steps"] > 0
    assert len((tmp_path / "w" / "episodes.csv").read_text().splitlines()) == 1 + 5
    check_against_episodes_csv(r, tmp_path / "w")  # the two workers' episodes, gathered


def test_speed_manoeuvres_count_runs_of_one_advisory_per_episode():
    """Always decelerate: every step of every aircraft is a speed change, but each aircraft makes one
    manoeuvre (a run of one advisory); alternating decelerate and hold makes every change a manoeuvre. Per
    episode exactly, with more environments than episodes to keep (those still in flight are not counted)."""
    from atc_torchrl.evaluation.rollout import ConstantPolicy, play
    from atc_torchrl.sim.base import DECELERATE, HOLD

    class Alternating(ConstantPolicy):
        def forward(self, td):
            self.action = DECELERATE if self.action == HOLD else HOLD
            return super().forward(td)

    env = make_env("A", num_envs=3, aircraft=3, compile=False, seed=5, arrival_min_s=36, arrival_max_s=60)
    raw = play(env, ConstantPolicy(DECELERATE), 4, progress=False)
    assert raw["speed_manoeuvres"] == raw["aircraft"] and len(raw["aircraft"]) == 4
    assert all(c > m for c, m in zip(raw["speed_changes"], raw["speed_manoeuvres"]))
    raw = play(env, Alternating(HOLD), 4, progress=False)
    assert raw["speed_manoeuvres"] == raw["speed_changes"] and sum(raw["speed_changes"]) > 0


def test_without_a_bar_long_evaluations_show_progress_lines(monkeypatch, project_log):
    import io

    from atc_torchrl.evaluation import rollout
    from atc_torchrl.evaluation.rollout import ConstantPolicy, play
    from atc_torchrl.experiments.evals import _Captured

    monkeypatch.setattr(rollout, "PROGRESS_S", 0.0)
    env = make_env("A", num_envs=2, aircraft=3, compile=False)
    play(env, ConstantPolicy(), 2, progress=False, desc="eval greedy")
    lines = [r.getMessage() for r in project_log.records if "eval greedy:" in r.getMessage()]
    assert lines and all(" / 2 episodes, " in line for line in lines)
    # in the experiments, the evaluation CLI's stderr is captured; its progress lines go on, named
    shown = io.StringIO()
    captured = _Captured("d2mav_a_A_s0_referee", shown)
    captured.write("[11:08:11] eval greedy: 40 / 200 episodes, 61 s\n")
    captured.write("[11:08:11] evaluation over 200 fresh episodes\n")
    captured.write("[11:08:12] resuming the evaluation after 70 episodes (partial_greedy.pt)\n")
    assert shown.getvalue() == ("[11:08:11] eval d2mav_a_A_s0_referee: eval greedy: 40 / 200 episodes, 61 s\n"
                                "[11:08:12] eval d2mav_a_A_s0_referee: resuming the evaluation after 70 episodes "
                                "(partial_greedy.pt)\n")
    assert "evaluation over" in captured.getvalue()


def test_a_stopped_one_episode_at_a_time_evaluation_resumes_where_it_stopped(checkpoint, tmp_path, capsys,
                                                                              monkeypatch, project_log):
    """num_envs=1 (as BlueSky plays) saves the episodes after each one: stopped after the first of two episodes
    of its second mode, the same command goes on and gives the same episodes, actions and statistics as a run
    never stopped; a partial file of another evaluation or an unreadable one starts over; nothing partial is
    left after a result."""
    from atc_torchrl.evaluation import partial as partial_mod

    # case B: the shortest routes (~100 steps an episode); base[3] is the seed
    base = [f"checkpoint={checkpoint}", "episodes=2", "num_envs=1", "seed=11", "progress=false", *SHORT, "case=B"]
    rc, full, err = _run([*base, f"out={tmp_path / 'full'}"], capsys)
    assert rc == 0, err
    assert not list((tmp_path / "full").glob("partial_*"))

    save = partial_mod.PartialEvaluation.save

    def stop_in_sampled(self, stats, *args):
        save(self, stats, *args)
        if self.fingerprint["mode"] == "sampled" and len(stats["score"]) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(partial_mod.PartialEvaluation, "save", stop_in_sampled)
    out = tmp_path / "stopped"
    rc, _, err = _run([*base, f"out={out}"], capsys)
    assert rc == 130 and "rerun the same command" in err
    assert not (out / "result.json").exists()
    assert {f.name for f in out.glob("partial_*")} == {"partial_greedy.pt", "partial_sampled.pt"}
    monkeypatch.setattr(partial_mod.PartialEvaluation, "save", save)
    rc, resumed, err = _run([*base, f"out={out}"], capsys)
    assert rc == 0, err
    assert [r.getMessage() for r in project_log.records if "resuming" in r.getMessage()] == [
        f"resuming the evaluation after 2 episodes ({out / 'partial_greedy.pt'})",
        f"resuming the evaluation after 1 episodes ({out / 'partial_sampled.pt'})"]
    assert (out / "episodes.csv").read_text() == (tmp_path / "full" / "episodes.csv").read_text()
    for m in ("greedy", "sampled"):
        for k in ("score_mean", "score_std", "los_pairs_per_episode", "action_counts", "agent_steps",
                  "speed_changes_per_episode", "speed_manoeuvres_per_aircraft"):
            assert resumed[m][k] == full[m][k], (m, k)
    assert not list(out.glob("partial_*"))

    # another evaluation's partial file (seed 12 here), or an unreadable one: starts over, same numbers
    other = tmp_path / "other"
    monkeypatch.setattr(partial_mod.PartialEvaluation, "save", stop_in_sampled)
    assert _run([*base[:3], "seed=12", *base[4:], f"out={other}"], capsys)[0] == 130
    monkeypatch.setattr(partial_mod.PartialEvaluation, "save", save)
    (other / "partial_greedy.pt").write_bytes(b"not a torch file")
    project_log.clear()
    rc, again, err = _run([*base, f"out={other}"], capsys)
    assert rc == 0, err
    msgs = [r.getMessage() for r in project_log.records]
    assert any("unreadable" in m and "partial_greedy.pt" in m for m in msgs)
    assert any("of another evaluation" in m and "partial_sampled.pt" in m for m in msgs)
    assert (other / "episodes.csv").read_text() == (tmp_path / "full" / "episodes.csv").read_text()

    # a partial file written by a version with other stats (here one without "sector"): starts over
    older = tmp_path / "older"
    monkeypatch.setattr(partial_mod.PartialEvaluation, "save", stop_in_sampled)
    assert _run([*base, f"out={older}"], capsys)[0] == 130
    monkeypatch.setattr(partial_mod.PartialEvaluation, "save", save)
    saved = torch.load(older / "partial_sampled.pt", weights_only=True)
    del saved["stats"]["sector"]
    torch.save(saved, older / "partial_sampled.pt")
    project_log.clear()
    rc, _, err = _run([*base, f"out={older}"], capsys)
    assert rc == 0, err
    assert any("holds the stats" in m and "partial_sampled.pt" in m for m in (r.getMessage() for r in project_log.records))
    assert (older / "episodes.csv").read_text() == (tmp_path / "full" / "episodes.csv").read_text()


def test_a_mix_of_sectors_is_summarised_per_sector(tmp_path, capsys):
    """Case D: result.json has each sector's episodes and score, which agree with episodes.csv's sector
    column; the table has a row for them."""
    rc, r, err = _run(["policy=random", "case=D", "aircraft=4", "episodes=12", "num_envs=6", "env.compile=false",
                       *SHORT, f"out={tmp_path}", "progress=false"], capsys)
    assert rc == 0, err
    per = r["scripted"]["per_sector"]
    assert list(per) == ["A", "B", "C"] and sum(v["episodes"] for v in per.values()) == 12
    with open(tmp_path / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    for i, (name, v) in enumerate(per.items()):
        mine = [int(row["score"]) for row in rows if int(row["sector"]) == i]
        assert v["episodes"] == len(mine)
        if mine:
            assert v["score_mean"] == pytest.approx(np.mean(mine), abs=1e-4)
    assert "score by sector" not in err and all(f"sector {k}" in err for k, v in per.items() if v["episodes"])
    for v in per.values():  # every controller metric, per sector too (evaluation/metrics.py)
        assert set(KEYS) <= set(v)


@pytest.mark.parametrize("path", sorted((ROOT / "policies").glob("*.pt")), ids=lambda p: p.name)
def test_every_shipped_policy_loads_and_acts(path):
    """Each file in policies/ still loads with this code (weights-only, its own config) and acts in its
    case's environment: a change to the networks or the checkpoint format cannot silently break them."""
    payload = load_checkpoint(path)
    net, cfg = network_from_checkpoint(payload, path)
    assert not {"optim", "rng", "env"} & set(payload)  # shipped: weights, config and record only
    e = cfg.env  # its observation: the features and advisory levers it was trained with
    env = make_env(e.case, num_envs=2, aircraft=4, compile=False, seed=0, features=e.features, advisory=e.advisory,
                   advisory_step_kt=e.advisory_step_kt, advisory_min_interval_s=e.advisory_min_interval_s,
                   reward={"change_psi": e.reward.change_psi})
    td = LogitsPolicy(net.eval(), greedy=True)(env.reset())
    action = td.get(("agents", "action"))
    assert action.shape == td.get(("agents", "mask")).shape and int(action.max()) <= 2
