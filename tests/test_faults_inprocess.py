"""Faults injected in this process: divergence, checkpoints with non-finite weights, resume with changed
settings, a full or read-only disk, best.pt across a resume, the run's log without logging set up, reproducible
multi-worker runs, GAE on a truncated episode, and an evaluation output folder that cannot be created. The runs
are the tiny configs of tests/test_training.py and the shared tiny checkpoint (tests/conftest.py)."""

import errno
import hashlib
import logging
import math
import re
import sys
from pathlib import Path

import pytest
import torch
import yaml
from tensordict import TensorDict

from atc_torchrl.checkpoint import ACTOR_PREFIX, load_checkpoint, non_finite
from atc_torchrl.errors import ConfigError, TrainingDiverged, WriteError
from atc_torchrl.models.policy import OBS_KEY, VALUE_KEY
from atc_torchrl.training.hooks import Hook
from atc_torchrl.training.ppo import ADV_KEY, TARGET_KEY, add_advantages
from atc_torchrl.training.trainer import Trainer, train
from tests.faults_helpers import EVERY, WORKERS, At, after_iterations, from_tiny_checkpoint, tiny
from tests.test_training import CROSS


# ----- 4: divergence, and checkpoints with non-finite weights -----------------------------------------------------
def nan_loss(trainer):
    """Every loss the update computes from now on is NaN."""
    real = trainer.loss.forward

    def forward(td):
        out = real(td)
        out.set("loss_objective", out.get("loss_objective") * float("nan"))
        return out

    trainer.loss.forward = forward


def infinite_steps(trainer):
    """Every optimiser step from now on takes the weights to inf / NaN (a finite loss and gradient)."""
    for group in trainer.optim.param_groups:
        group["lr"] = float("inf")


@pytest.mark.parametrize("fault,what", [(nan_loss, "loss"), (infinite_steps, "weight after the step")],
                         ids=["nan_loss", "infinite_step"])
def test_divergence_is_one_line_and_keeps_the_last_good_checkpoint(tmp_path, fault, what):
    run = tmp_path / "run"
    with pytest.raises(TrainingDiverged) as info:
        train(tiny("train.iterations=50", EVERY), run, hooks=[At("update", fault, after_iterations(2))])
    msg = str(info.value)
    m = re.match(rf"the update diverged at iteration (\d+): 5 optimiser steps in a row had a non-finite {what} "
                 r"\(each was skipped\); lower algo.lr", msg)
    assert m and int(m.group(1)) >= 3, msg
    kept = re.findall(r"(\S+\.pt) \(iteration (\d+)\)", msg)  # what it says it kept
    assert (str(run / "checkpoints" / "last.pt"), str(int(m.group(1)) - 1)) in kept, msg
    for path, iteration in kept:
        assert load_checkpoint(path)["counters"]["iteration"] == int(iteration), msg
    for f in run.rglob("*.pt"):
        assert not non_finite(load_checkpoint(f)["loss"]), f
    assert not list(run.rglob("*.tmp"))


def test_non_finite_checkpoints_are_refused_by_evaluation_and_resume(tiny_checkpoint, tmp_path, monkeypatch, capsys):
    from atc_torchrl.__main__ import main as command

    payload = torch.load(tiny_checkpoint, weights_only=True)
    key = next(k for k, v in payload["loss"].items() if k.startswith(ACTOR_PREFIX) and v.is_floating_point())
    payload["loss"][key].view(-1)[0] = float("nan")
    bad = tmp_path / "nan" / "checkpoints" / "last.pt"
    bad.parent.mkdir(parents=True)
    torch.save(payload, bad)
    before = bad.read_bytes()
    monkeypatch.setattr(sys, "argv", ["atc_torchrl"])  # the dispatcher sets it
    assert command(["evaluate", f"checkpoint={bad}", "episodes=2", "num_envs=2", "progress=false"]) == 2
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "not finite" in lines[0] and "Traceback" not in err, err
    named = re.search(r"\((\S+) holds NaN or inf\)", lines[0])  # the spoilt tensor (the bare network's name)
    assert named and key.endswith(named.group(1)), lines[0]
    assert not out.strip() and not (tmp_path / "nan" / "eval").exists()  # nothing played, nothing written
    with pytest.raises(ConfigError, match=rf"not finite \(\S*{re.escape(key)} holds NaN or inf\)"):
        train(from_tiny_checkpoint(f"resume={bad}", "train.iterations=2"), tmp_path / "resumed")
    assert not (tmp_path / "resumed" / "checkpoints" / "last.pt").exists()
    assert bad.read_bytes() == before


# ----- 5: resume applies this run's hyperparameters -----------------------------------------------------------
def test_resume_applies_the_new_learning_rate(tiny_checkpoint, tmp_path):
    ck = load_checkpoint(tiny_checkpoint)
    assert {g["lr"] for g in ck["optim"]["param_groups"]} != {0.00037}
    trainer = Trainer(from_tiny_checkpoint("algo.lr=0.00037", f"resume={tiny_checkpoint}"), tmp_path / "resumed")
    try:
        assert [g["lr"] for g in trainer.optim.param_groups] == [0.00037] * len(ck["optim"]["param_groups"])
        steps = {int(s["step"]) for s in trainer.optim.state_dict()["state"].values()}
        assert steps == {int(s["step"]) for s in ck["optim"]["state"].values()} and steps != {0}  # Adam restored
    finally:
        trainer.close()
    assert yaml.safe_load((tmp_path / "resumed" / "config.yaml").read_text())["algo"]["lr"] == 0.00037


# ----- 6: resume with another env config --------------------------------------------------------------------
def test_resume_with_another_case_starts_fresh_episodes_and_another_aircraft_count_is_refused(tiny_checkpoint,
                                                                                             tmp_path):
    same = train(from_tiny_checkpoint("train.iterations=2", f"resume={tiny_checkpoint}"), tmp_path / "same")
    assert "the in-process simulator state is restored" in (tmp_path / "same" / "train.log").read_text()
    b = tmp_path / "b"
    result = train(from_tiny_checkpoint("+case=B", "train.iterations=2", f"resume={tiny_checkpoint}"), b)
    assert same["iterations"] == result["iterations"] == 2 and result["case"] == "B"
    log = (b / "train.log").read_text()
    assert "resume starts fresh episodes: the env config differs from the checkpoint's in env.case" in log
    assert "the in-process simulator state is restored" not in log
    assert f"training d2mav_a on case B in {b}" in log
    with pytest.raises(ConfigError) as info:
        train(from_tiny_checkpoint(f"resume={tiny_checkpoint}", "env.aircraft=7"), tmp_path / "more_aircraft")
    msg = str(info.value)
    assert "env.aircraft=4" in msg and "asks for 7" in msg and "init_from=" in msg, msg


# ----- 8: disk full / read-only: WriteError naming the file, nothing partial, the previous last.pt kept --------
@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS], ids=["disk_full", "read_only"])
def test_a_failed_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch, code):
    import atc_torchrl.checkpoint as checkpoint

    run = tmp_path / "run"
    last = run / "checkpoints" / "last.pt"
    attempts = []

    def failing_save(obj, f, *args, **kwargs):  # a few bytes reach the disk, then it is full
        attempts.append(Path(f))
        with open(f, "wb") as fh:
            fh.write(b"PK\x03\x04 torn")
        raise OSError(code, {errno.ENOSPC: "No space left on device", errno.EROFS: "Read-only file system"}[code])

    class FailAfterFirstCheckpoint(Hook):
        before = None

        def on_phase_end(self, trainer, phase, value):
            if phase == "checkpoint" and self.before is None:
                self.before = last.read_bytes()
                monkeypatch.setattr(checkpoint.torch, "save", failing_save)

    hook = FailAfterFirstCheckpoint()
    with pytest.raises(WriteError) as info:
        train(tiny("train.iterations=5", "checkpoint.every=1"), run, hooks=[hook])
    msg = str(info.value)
    assert str(last) in msg, msg
    assert ("No space left" if code == errno.ENOSPC else "Read-only file system") in msg, msg
    assert attempts == [last.with_name("last.pt.tmp")]  # the partial file was written, then removed
    assert not list(run.rglob("*.tmp"))
    assert last.read_bytes() == hook.before
    assert load_checkpoint(last)["counters"]["iteration"] == 1


# ----- 9: best.pt after resume --------------------------------------------------------------------------------
class BestWatch(Hook):
    """After every checkpoint phase: when best.pt was rewritten, the best score it records."""

    def __init__(self, path: Path):
        self.path, self.digest, self.scores = path, None, []

    def on_phase_end(self, trainer, phase, value):
        if phase != "checkpoint" or not self.path.is_file():
            return
        digest = hashlib.sha1(self.path.read_bytes()).hexdigest()
        if digest != self.digest:
            self.digest = digest
            score = float(load_checkpoint(self.path)["counters"]["best_score"])
            assert score == trainer.counters["best_score"]
            self.scores.append(score)


# best.pt by selection on fresh episodes (the default; here 2 episodes per mode every 4 training episodes and
# at the end), and by the training rolling score (checkpoint.select_episodes=0); short episodes (CROSS)
RULES = {"selection": (["checkpoint.select_episodes=2", "checkpoint.select_every=4"], 4),
         "training_window": ([], 5)}


@pytest.mark.parametrize("rule", sorted(RULES))
def test_resume_carries_the_best_score_and_best_pt_only_improves(tmp_path, rule):
    run = tmp_path / "run"
    best, last = run / "checkpoints" / "best.pt", run / "checkpoints" / "last.pt"
    watch = BestWatch(best)
    overrides, iterations = RULES[rule]
    common = [*CROSS, "convergence.window=3", "checkpoint.every=0", *overrides]
    train(tiny(*common, f"train.iterations={iterations}"), run, hooks=[watch])
    assert watch.scores, "no best.pt was written: the test needs finished episodes"
    ck = load_checkpoint(best)
    saved = float(ck["counters"]["best_score"])
    assert ck["counters"]["best_rule"] == rule and ("selection" in ck) == (rule == "selection")
    assert float(load_checkpoint(last)["counters"]["best_score"]) == saved == watch.scores[-1]
    first_run = len(watch.scores)

    trainer = Trainer(tiny(*common, f"train.iterations={3 * iterations}", f"resume={last}"),
                      run, hooks=[watch])  # the same run dir: the saved best.pt is the one to beat
    try:
        assert math.isfinite(trainer.counters["best_score"]) and trainer.counters["best_score"] == saved
        trainer.run()
    finally:
        trainer.close()
    assert all(a < b for a, b in zip(watch.scores, watch.scores[1:])), watch.scores  # rewritten only when higher
    assert all(s > saved for s in watch.scores[first_run:]), (saved, watch.scores)


# ----- 10: the run's log ---------------------------------------------------------------------------------------
def test_train_log_holds_the_run_lines_without_logging_set_up(tmp_path):
    log = logging.getLogger("atc_torchrl")
    level = log.level
    log.setLevel(logging.NOTSET)  # as a caller of train() that set no logging up (root: WARNING)
    root = logging.getLogger().level
    logging.getLogger().setLevel(logging.WARNING)
    try:
        train(tiny("train.iterations=1"), tmp_path / "run")
        assert log.level == logging.NOTSET  # put back
    finally:
        log.setLevel(level)
        logging.getLogger().setLevel(root)
    text = (tmp_path / "run" / "train.log").read_text()
    assert f"training d2mav_a on case A in {tmp_path / 'run'}" in text, text


# ----- 11: reproducible runs with worker processes ---------------------------------------------------------------
def test_multi_worker_runs_are_reproducible(tmp_path):
    for name, seed in (("a", 0), ("b", 0), ("other", 1)):
        train(tiny(*WORKERS, "train.iterations=2", f"seed={seed}"), tmp_path / name)
    a, b, other = (load_checkpoint(tmp_path / n / "checkpoints" / "last.pt")["loss"] for n in ("a", "b", "other"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    assert any(not torch.equal(a[k], other[k]) for k in a if a[k].is_floating_point())  # the seed is applied
    # not equal because nothing happened: both updates moved the policy, by the same amount in both runs
    kl = [(tmp_path / n / "csv" / n / "scalars" / "kl_approx.csv").read_text() for n in ("a", "b")]
    assert kl[0] == kl[1] and all(abs(float(line.split(",")[1])) > 1e-7 for line in kl[0].splitlines())


# ----- 12: GAE bootstraps a truncated episode from its own last state ---------------------------------------------
class FakeBody:
    """V(obs) = 10 * obs[..., 0] + 1, written where the critic writes it."""

    def __init__(self):
        self.calls = []

    def __call__(self, td):
        self.calls.append(td.batch_size)
        td.set(VALUE_KEY, 10 * td.get(OBS_KEY)[..., :1] + 1)
        return td


def test_a_truncated_episode_bootstraps_from_its_own_last_state():
    """E=1, T=3, two aircraft slots. At t=0 the episode is truncated (time limit: done, not terminated) and a
    new one starts at t=1; slot 1's aircraft left at t=0 (terminated: nothing to bootstrap)."""
    E, T, M, K = 1, 3, 2, 2
    x = torch.tensor([1.0, 2.0, 3.0])  # slot 0's observation at t = 0, 1, 2 (slot 1: x + 0.5)
    x_next = torch.tensor([5.0, 3.0, 4.0])  # t=0: the truncated episode's final state, not t=1's first state

    def obs(v):  # [E, T, M, 2]
        per_slot = torch.stack([v, v + 0.5], dim=-1)
        return torch.stack([per_slot, torch.zeros_like(per_slot)], dim=-1).unsqueeze(0)

    def agents(v, **extra):
        return TensorDict({
            "observation": obs(v), "intruders": torch.zeros(E, T, M, K, 3),
            "intruder_mask": torch.zeros(E, T, M, K, dtype=torch.bool), "mask": torch.ones(E, T, M, dtype=torch.bool),
            **extra,
        }, batch_size=[E, T, M])

    flag = lambda rows: torch.tensor(rows, dtype=torch.bool).view(E, T, M, 1)  # noqa: E731
    stored = 10 * obs(x)[..., :1] + 1  # V(s_t) written while collecting
    reward = torch.tensor([[1.0, 0.5], [2.0, 0.25], [3.0, 0.75]]).view(E, T, M, 1)
    truncated = torch.tensor([True, False, False]).view(E, T, 1)
    batch = TensorDict({
        "agents": agents(x, state_value=stored),
        "next": TensorDict({
            "agents": agents(x_next, reward=reward, done=flag([[1, 1], [0, 0], [0, 0]]),
                             terminated=flag([[0, 1], [0, 0], [0, 0]])),
            "truncated": truncated, "done": truncated.clone(), "terminated": torch.zeros(E, T, 1, dtype=torch.bool),
        }, batch_size=[E, T]),
    }, batch_size=[E, T])
    body = FakeBody()
    add_advantages(batch, body, gamma=0.9, lmbda=0.8)
    # By hand, slot 0: V = 11, 21, 31; next V = V(5) = 51 (own last state), 31, V(4) = 41.
    #   delta = 1 + .9*51 - 11 = 35.9 (episode ends: adv0 = delta0), 2 + .9*31 - 21 = 8.9, 3 + .9*41 - 31 = 8.9
    #   adv = 35.9, 8.9 + .72 * 8.9 = 15.308, 8.9.  (Bootstrapping from the next episode's V(2) = 21: 8.9.)
    # Slot 1: V = 16, 26, 36; terminated at t=0: adv0 = 0.5 - 16 = -15.5;
    #   delta = .25 + .9*36 - 26 = 6.65, .75 + .9*46 - 36 = 6.15; adv = 6.65 + .72*6.15 = 11.078, 6.15.
    expected = torch.tensor([[35.9, -15.5], [15.308, 11.078], [8.9, 6.15]]).view(E, T, M, 1)
    torch.testing.assert_close(batch.get(ADV_KEY), expected, rtol=0, atol=1e-4)
    torch.testing.assert_close(batch.get(TARGET_KEY), expected + stored, rtol=0, atol=1e-4)


# ----- 13: the evaluation checks its output folder before playing ----------------------------------------------
def test_evaluation_fails_on_an_uncreatable_out_folder_before_playing(tmp_path, monkeypatch, capsys):
    from atc_torchrl.__main__ import main as command

    regular = tmp_path / "file.txt"
    regular.write_text("x")
    monkeypatch.setattr(sys, "argv", ["atc_torchrl"])  # the dispatcher sets it
    assert command(["evaluate", "policy=hold", f"out={regular / 'out'}", "episodes=2", "num_envs=2"]) == 2
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and lines[0].startswith(f"error: cannot create the output folder {regular / 'out'}"), err
    assert "Traceback" not in err
    assert "eval:" not in err and "score" not in err, err  # no progress bar, no results table
    assert not out.strip()  # no result JSON
    assert regular.read_text() == "x"
