"""Training end to end: train.py runs (in this process; with forked or spawned worker processes), resume equals
an uninterrupted run, bad checkpoints get one clear error, best.pt is selected on fresh episodes of its own
seed stream (by the lower of the greedy and sampled scores), or by the training window when selection is off."""

import json
import math
import os
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from atc_torchrl.errors import ConfigError
from atc_torchrl.checkpoint import load_checkpoint
from atc_torchrl.training.trainer import Hook, Trainer, train
from atc_torchrl.utils.seeding import derive_seed

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "model.enc_dim=16", "model.hidden_dim=32", "collector.parallel_episodes=4", "collector.steps=16",
    "env.aircraft=6", "env.arrival_min_s=36", "env.arrival_max_s=60", "logger.wandb.enabled=false",
    "algo.minibatch_size=256", "algo.epochs=2", "threads=1",
    # What these runs test is training: no final 50-episode evaluation, no selection of best.pt on fresh episodes
    # (best.pt by the training rolling score) and no torch.compile of the simulator (auto compiles at >= 16
    # episodes side by side, e.g. that evaluation); a test that wants any of them sets it.
    "train.eval_episodes=0", "checkpoint.select_episodes=0", "env.compile=false",
]
# Short episodes: two 60 nm routes crossing (tests/data/cross.yaml), 4 aircraft, so that episodes end and
# restart within a few 32-step iterations (a case-A episode lasts at least 134 steps).
CROSS = [f"env.case={ROOT / 'tests' / 'data' / 'cross.yaml'}", "env.aircraft=4", "collector.steps=32"]


def config(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        from omegaconf import OmegaConf

        return OmegaConf.to_container(compose("config", overrides=[*TINY, *overrides]), resolve=True)


def _csv(run_dir, name):
    paths = list((run_dir / "csv").rglob(f"{name}.csv"))
    assert len(paths) == 1, f"{name}.csv: {paths or 'not written'}"
    path = paths[0]
    return [(int(step), float(v)) for step, v in (line.split(",") for line in path.read_text().splitlines())]


def test_train_py_in_process_writes_run_dir_and_result(tmp_path, monkeypatch, capsys):
    """train.py's Hydra app in this process (run_train_py_here), W&B on (offline): the run dir, result.json,
    the final evaluation, the CSV scalars and the W&B offline run."""
    code, out, err = run_train_py_here(monkeypatch, capsys, *TINY, *CROSS, "train.iterations=3",
                                       "train.eval_episodes=4", "logger.wandb.enabled=true",
                                       f"hydra.run.dir={tmp_path}")
    assert code == 0, err[-3000:]
    result = json.loads(out.strip().splitlines()[-1])  # the last stdout line is the result JSON
    assert result["iterations"] == 3 and result["case"] == CROSS[0].split("=", 1)[1]
    for name in ("config.yaml", "result.json", "checkpoints/last.pt"):
        assert (tmp_path / name).is_file(), name
    assert json.loads((tmp_path / "result.json").read_text()) == result
    assert result["episodes"] > 0
    # the final evaluation ran in both modes on the same fresh episodes (the stream "eval")
    assert sorted(result["eval"]) == ["greedy", "sampled"]
    g, s = result["eval"]["greedy"], result["eval"]["sampled"]
    assert g["episodes"] == s["episodes"] == 4 and g["eval_seed"] == s["eval_seed"] == derive_seed(0, "eval")
    assert sum(g["action_counts"].values()) == g["agent_steps"] and s["agent_steps"] > 0
    log = (tmp_path / "train.log").read_text()
    assert (f"evaluation over 4 fresh episodes: greedy {g['score_mean']:.3f} +- {g['score_std']:.3f}, "
            f"sampled {s['score_mean']:.3f} +- {s['score_std']:.3f}") in log, log
    for mode in ("greedy", "sampled"):  # both scalars, at the last iteration
        assert _csv(tmp_path, f"eval_score_mean_{mode}") == [(3, pytest.approx(result["eval"][mode]["score_mean"]))]
    # one CSV row per iteration for each scalar; the last rolling score is the result's
    rolling, objective = _csv(tmp_path, "score_rolling"), _csv(tmp_path, "loss_objective")
    assert [step for step, _ in rolling] == [step for step, _ in objective] == [1, 2, 3]
    assert rolling[-1][1] == pytest.approx(result["score_rolling"], abs=1e-4)
    assert all(math.isfinite(v) for _, v in rolling + objective)
    assert list((tmp_path / "wandb").glob("offline-run-*")), "W&B offline run missing"


def test_train_with_worker_processes_forked_or_spawned(tmp_path):
    """train() with two collector workers, in this process, forked and spawned (tests/test_faults_*.py run
    train.py with workers for real: reproducibility across seeds, signals, a killed worker). The two start
    methods give the same run bit for bit: the workers seed themselves from the run seed."""
    runs = {m: train(config("collector.workers=2", "train.iterations=2", f"collector.start_method={m}"),
                     tmp_path / m) for m in ("fork", "spawn")}
    assert runs["fork"]["iterations"] == runs["spawn"]["iterations"] == 2
    fork, spawn = (load_checkpoint(tmp_path / m / "checkpoints" / "last.pt") for m in ("fork", "spawn"))
    for ck in (fork, spawn):
        assert ck["counters"]["iteration"] == 2 and ck["counters"]["frames"] == 2 * 4 * 16  # 2 workers x 2 episodes
        assert "env" not in ck  # worker simulators are not checkpointed: resume starts fresh episodes there
    for key in ("loss", "optim", "tracker"):
        assert_identical(fork[key], spawn[key], key)


def assert_identical(a, b, where="checkpoint"):
    """Nested dicts / lists of tensors and plain values, equal bit for bit (dtype and shape too)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), (where, sorted(a), sorted(b) if isinstance(b, dict) else b)
        for k in a:
            assert_identical(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_identical(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), where
    else:
        assert a == b, (where, a, b)


def test_resume_equals_uninterrupted_run(tmp_path):
    """4 iterations in one go == 2 iterations, then resumed for 2 more: episodes end and restart in both
    halves (the second half's new episodes come from the restored scenario generator), and the whole
    checkpoint (weights, optimiser, counters, episode stats, RNG streams, every tensor of the episodes in
    flight, their last observation and generator) is the same bit for bit."""
    full = tmp_path / "full"
    train(config(*CROSS, "train.iterations=4", "checkpoint.every=100"), full)
    first = tmp_path / "first"
    train(config(*CROSS, "train.iterations=2"), first)
    resumed = tmp_path / "resumed"
    train(config(*CROSS, "train.iterations=4", f"resume={first / 'checkpoints' / 'last.pt'}"), resumed)
    h = load_checkpoint(first / "checkpoints" / "last.pt")
    a = load_checkpoint(full / "checkpoints" / "last.pt")
    b = load_checkpoint(resumed / "checkpoints" / "last.pt")
    envs = 4  # collector.parallel_episodes of TINY
    # the test means something: episodes ended, and new ones started, in each half
    assert 0 < len(h["tracker"]["stats"]["score"]) < len(a["tracker"]["stats"]["score"])
    assert envs < h["env"]["episodes_started"] < a["env"]["episodes_started"]
    assert a["counters"]["iteration"] == b["counters"]["iteration"] == 4
    for ck in (a, b):
        del ck["config"], ck["counters"]["wall_s"]  # the run's own settings (resume=, checkpoint.every) and clock
    assert sorted(a) == sorted(b) and {"env", "tracker", "counters", "loss", "optim", "rng"} <= set(a)
    assert set(a["env"]) >= {"state", "obs", "rng", "episodes_started"}
    for k in ["env", "tracker", *sorted(set(a) - {"env", "tracker"})]:
        assert_identical(a[k], b[k], k)


def test_corrupt_and_mismatched_checkpoints_get_one_clear_error(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(ConfigError, match="corrupt"):
        train(config(f"resume={bad}", "train.iterations=1"), tmp_path / "r1")
    assert bad.read_bytes() == b"\x00not a checkpoint" * 10  # never overwritten
    with pytest.raises(ConfigError, match="no such file"):
        train(config(f"resume={tmp_path / 'missing.pt'}", "train.iterations=1"), tmp_path / "r2")
    train(config("train.iterations=1"), tmp_path / "ok")
    with pytest.raises(ConfigError, match="does not match"):
        train(config("model.hidden_dim=48", f"resume={tmp_path / 'ok' / 'checkpoints' / 'last.pt'}"), tmp_path / "r3")


def run_train_py_here(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    """train.py's `__main__` block in this process (argv patched): the same code as `python train.py args`
    without 3 s of imports; -> (exit code, stdout, stderr)."""
    import logging
    import runpy

    from hydra.core.global_hydra import GlobalHydra

    # Hydra's job logging and train.py's setup_logging configure the process's loggers (root handlers bound to
    # this test's captured streams): put every logger back as it was, so that later tests see no trace of it.
    loggers = [logging.getLogger(), *(v for v in logging.Logger.manager.loggerDict.values() if isinstance(v, logging.Logger))]
    saved = [(lg, list(lg.handlers), lg.level, lg.propagate, lg.disabled) for lg in loggers]
    monkeypatch.setattr(sys, "argv", ["train.py", *args])
    monkeypatch.setenv("TORCHRL_CONSOLE_STREAM", os.environ.get("TORCHRL_CONSOLE_STREAM", "stderr"))
    code = 0
    GlobalHydra.instance().clear()
    try:
        runpy.run_path(str(ROOT / "train.py"), run_name="__main__")
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        GlobalHydra.instance().clear()  # so that the next compose (config()) starts afresh
        for lg, handlers, level, propagate, disabled in saved:
            lg.handlers[:] = handlers
            lg.setLevel(level)
            lg.propagate, lg.disabled = propagate, disabled
        for name, lg in list(logging.Logger.manager.loggerDict.items()):  # loggers the run created
            if isinstance(lg, logging.Logger) and all(lg is not s[0] for s in saved):
                lg.handlers.clear()
        torch.set_num_threads(1)  # the runs set threads= for this process
    out, err = capsys.readouterr()
    return code, out, err


def test_train_py_bad_override_is_one_clear_error(tmp_path, monkeypatch, capsys):
    code, out, err = run_train_py_here(monkeypatch, capsys, *TINY, "env.aircraft=0", f"hydra.run.dir={tmp_path / 'run'}")
    assert code == 2
    assert err.strip() == "error: env.aircraft = 0: must be a positive integer"  # one line, no traceback
    assert not out and not (tmp_path / "run").exists()


# ----- best.pt: selection on fresh episodes -------------------------------------------------------------------
# a selection at every iteration in which episodes ended, 2 fresh episodes per mode (CROSS: short ones)
SELECT = ["convergence.window=1", "checkpoint.select_every=1", "checkpoint.select_episodes=2"]


class SelectWatch(Hook):
    """Each selection's record and the weights it scored; whether each checkpoint phase rewrote best.pt."""

    def __init__(self, best: Path):
        self.best, self.records, self.weights, self.rewrites, self._stamp = best, [], [], [], None
        self.trainer = None

    def on_phase_start(self, trainer, phase):
        self.trainer = trainer

    def on_phase_end(self, trainer, phase, value):
        if phase == "select":
            self.records.append(value)
            self.weights.append({k: v.clone() for k, v in trainer.loss.state_dict().items()})
        elif phase == "checkpoint" and self.best.is_file():
            stamp = self.best.read_bytes()
            if stamp != self._stamp:
                self._stamp = stamp
                self.rewrites.append(len(self.records) - 1)  # the selection that chose the new best.pt


def test_selection_plays_its_own_seed_stream_and_leaves_training_alone(tmp_path, monkeypatch):
    """Selections build their environments from derive_seed(seed, "select"), the final evaluation from "eval":
    other traffic. The last selection scores the final weights; best.pt records its selection; and the run
    trains the very weights of a run without selection or evaluation."""
    import atc_torchrl

    real, built = atc_torchrl.make_env, []
    watch = SelectWatch(tmp_path / "sel" / "checkpoints" / "best.pt")

    def spy(*args, **kwargs):  # (phase, env seed) of each environment the selections and the evaluation build
        if watch.trainer is not None and watch.trainer.phase in ("select", "evaluate"):
            built.append((watch.trainer.phase, kwargs["seed"]))
        return real(*args, **kwargs)

    monkeypatch.setattr(atc_torchrl, "make_env", spy)
    # every 4 episodes: at iterations 2 and 3 (5 and 8 episodes), not at iteration 4 (11): then the final one
    cfg = config(*CROSS, "convergence.window=1", "checkpoint.select_every=4", "checkpoint.select_episodes=2",
                 "train.iterations=4", "train.eval_episodes=2")
    result = train(cfg, tmp_path / "sel", hooks=[watch])
    n, its = len(watch.records), [r["iteration"] for r in watch.records]
    assert n >= 2 and its[-2] < 4, f"the test needs selections before the last iteration and none in it: {its}"
    assert its[-1] == result["iterations"] == 4  # the final weights
    select_seed, eval_seed = derive_seed(0, "select"), derive_seed(0, "eval")
    assert built == [("select", select_seed)] * (2 * n) + [("evaluate", eval_seed)] * 2  # a pair per selection
    envs = [real(num_envs=2, seed=s, **cfg["env"]) for s in (select_seed, eval_seed)]
    for env in envs:
        env.reset()
    assert not torch.equal(envs[0].state["arrival"], envs[1].state["arrival"])  # other traffic

    best = load_checkpoint(tmp_path / "sel" / "checkpoints" / "best.pt")
    sel = best["selection"]
    assert sel["stream"] == "select" and sel["env_seed"] == select_seed and sel["episodes"] == 2
    assert sel["score"] == min(sel["greedy"], sel["sampled"]) == result["best_score"] == best["counters"]["best_score"]
    assert result["best"] == {"rule": "selection", "score": sel["score"], "greedy": sel["greedy"],
                              "sampled": sel["sampled"], "episode": sel["at_episode"], "iteration": sel["iteration"],
                              "path": str(tmp_path / "sel" / "checkpoints" / "best.pt")}
    assert result["best_episode"] == sel["at_episode"]
    log = (tmp_path / "sel" / "train.log").read_text()
    assert (f"selection at episode {sel['at_episode']}: greedy {sel['greedy']:.3f}, sampled {sel['sampled']:.3f}"
            " -> best.pt") in log, log
    assert [len(_csv(tmp_path / "sel", f"select_score_{m}")) for m in ("greedy", "sampled")] == [n, n]

    monkeypatch.setattr(atc_torchrl, "make_env", real)
    train(config(*CROSS, "train.iterations=4"), tmp_path / "plain")  # no selection, no evaluation
    a, b = (load_checkpoint(tmp_path / d / "checkpoints" / "last.pt") for d in ("sel", "plain"))
    for key in ("loss", "optim", "rng", "tracker", "env"):
        assert_identical(a[key], b[key], key)


def _scripted_selections(monkeypatch, scores):
    """Trainer.fresh_episodes returns these (greedy, sampled) mean scores, one pair per selection, then (0, 0)."""
    it = iter(scores)

    def fresh_episodes(self, stream, n, progress=False):
        assert stream == "select" and n == 2
        g, s = next(it, (0, 0))
        return {m: {"score_mean": float(v), "score_std": 0.0, "eval_seed": 7}
                for m, v in (("greedy", g), ("sampled", s))}

    monkeypatch.setattr(Trainer, "fresh_episodes", fresh_episodes)


def test_best_pt_is_replaced_only_when_the_lower_of_the_two_scores_improves(tmp_path, monkeypatch):
    """Scores (greedy, sampled) -> lower: (1, 3) 1 new best; (5, 0.5) 0.5 kept (a high greedy score does not
    help a policy that fails when sampled); (2, 2) 2 new best; (4, 1.5) kept; (3, 3) 3 new best; (3, 4) 3 kept
    (a tie is no improvement); (0, 9) kept."""
    _scripted_selections(monkeypatch, [(1, 3), (5, 0.5), (2, 2), (4, 1.5), (3, 3), (3, 4), (0, 9)])
    best = tmp_path / "checkpoints" / "best.pt"
    watch = SelectWatch(best)
    result = train(config(*CROSS, *SELECT, "train.iterations=12"), tmp_path, hooks=[watch])
    records = watch.records
    assert len(records) >= 7, "the test needs seven selections"
    assert [r["best"] for r in records[:7]] == [True, False, True, False, True, False, False]
    assert watch.rewrites == [0, 2, 4]  # best.pt written at those selections only
    ck = load_checkpoint(best)
    assert_identical(ck["loss"], watch.weights[4], "best.pt")  # the weights the best selection scored
    c = ck["counters"]
    assert (c["best_score"], c["best_greedy"], c["best_sampled"], c["best_rule"]) == (3.0, 3.0, 3.0, "selection")
    assert (c["best_episode"], c["best_iteration"]) == (records[4]["at_episode"], records[4]["iteration"])
    assert ck["selection"] == {**records[4], "best": True}
    assert result["best"]["score"] == 3.0 and result["best"]["episode"] == records[4]["at_episode"]
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["counters"]["best_score"] == 3.0
    log = (tmp_path / "train.log").read_text()
    assert (f"selection at episode {records[1]['at_episode']}: greedy 5.000, sampled 0.500; kept best.pt "
            f"(1.000, episode {records[0]['at_episode']})") in log, log


def test_select_episodes_0_ranks_best_pt_by_the_training_window(tmp_path, monkeypatch):
    """checkpoint.select_episodes=0 (TINY): no selection; best.pt = the weights of the best rolling score."""
    def no_selection(self, stream, n, progress=False):
        raise AssertionError("fresh episodes played with checkpoint.select_episodes=0")

    monkeypatch.setattr(Trainer, "fresh_episodes", no_selection)
    watch = SelectWatch(tmp_path / "checkpoints" / "best.pt")
    result = train(config(*CROSS, "convergence.window=3", "checkpoint.select_every=1", "train.iterations=6"),
                   tmp_path, hooks=[watch])
    assert watch.records == [] and watch.rewrites, "the test needs a best.pt"
    ck = load_checkpoint(tmp_path / "checkpoints" / "best.pt")
    assert "selection" not in ck and ck["counters"]["best_rule"] == "training_window"
    assert result["best"]["rule"] == "training_window" and result["best"]["greedy"] is None
    assert result["best_score"] == ck["counters"]["best_score"] == max(_rolling_after_window(tmp_path, 3))


def test_a_run_resumed_from_last_pt_alone_gets_its_best_pt_back(tmp_path):
    """last.pt carries best.pt's contents: a run resumed from last.pt alone (another machine, a clone with
    only last.pt committed) writes the best.pt its counters describe; a last.pt of before that change, resumed
    in its own folder, carries that folder's best.pt on."""
    first = tmp_path / "first"
    window = ("convergence.window=3", "checkpoint.select_every=1")
    train(config(*CROSS, *window, "train.iterations=4"), first)
    best = load_checkpoint(first / "checkpoints" / "best.pt")
    last = load_checkpoint(first / "checkpoints" / "last.pt")
    assert math.isfinite(last["counters"]["best_score"]), "the test needs a best.pt"
    assert_identical(last["best_pt"]["loss"], best["loss"], "last.pt's best_pt")
    alone = tmp_path / "alone.pt"  # last.pt without its folder
    (first / "checkpoints" / "last.pt").rename(alone)
    moved = tmp_path / "moved"
    result = train(config(*CROSS, *window, "train.iterations=4", f"resume={alone}"), moved)
    restored = load_checkpoint(moved / "checkpoints" / "best.pt")
    assert_identical(restored["loss"], best["loss"], "best.pt written from last.pt")
    assert restored["counters"] == best["counters"]
    assert result["best"]["path"] == str(moved / "checkpoints" / "best.pt")
    assert "from the resumed last.pt" in (moved / "train.log").read_text()

    del last["best_pt"]  # as written before last.pt carried it
    old = first / "checkpoints" / "last.pt"
    torch.save(last, old)
    train(config(*CROSS, *window, "train.iterations=4", f"resume={old}"), first)
    assert_identical(load_checkpoint(old)["best_pt"]["loss"], best["loss"], "carried on from the folder's best.pt")


def _rolling_after_window(run_dir, window):
    """The rolling scores logged once `window` episodes were played (from the CSV scalars)."""
    episodes = dict(_csv(run_dir, "episodes"))
    return [v for step, v in _csv(run_dir, "score_rolling") if episodes[step] >= window]


def test_a_mix_of_sectors_logs_each_sectors_rolling_score(tmp_path):
    """Case D: score_rolling_A, _B, _C each iteration, each the mean of its own sector's recent episodes."""
    result = train(config("env.case=D", "env.aircraft=3", "train.iterations=14"), tmp_path)
    assert result["episodes"] > 0
    tracker = load_checkpoint(tmp_path / "checkpoints" / "last.pt")["tracker"]["stats"]
    for i, name in enumerate("ABC"):
        rows = _csv(tmp_path, f"score_rolling_{name}")
        assert [step for step, _ in rows] == list(range(1, 15))
        mine = [s for s, sec in zip(tracker["score"].tolist(), tracker["sector"].tolist()) if sec == i]
        assert (math.isnan(rows[-1][1]) and not mine) or rows[-1][1] == pytest.approx(sum(mine) / len(mine), abs=1e-4)
