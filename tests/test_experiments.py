"""The experiments command end to end on the tiny budget: every experiment's CSV, Markdown (with the paper's
figures) and PNG; a second invocation skips finished jobs and resumes an interrupted one from its last.pt;
bad input is one line and exit 2; a shipped policy loads in the evaluation."""

import csv
import json
import shutil

import pytest
import torch

from atc_torchrl.commands.experiments import job_threads, main
from atc_torchrl.experiments.budgets import BUDGETS
from atc_torchrl.experiments.evals import bluesky_installed
from atc_torchrl.experiments.registry import ALL

# One case and D2MAV-A in the performance table (actions adds D2MAV, transfer C and D): five training jobs
# One thread per job: pytest runs two files at once on two cores
ARGS = ["--budget", "tiny", "--jobs", "1", "--threads", "1", "--cases", "A", "--variants", "d2mav_a"]
TINY = BUDGETS["tiny"]


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiments")
    assert main(["all", *ARGS, "--out", str(out)]) == 0
    return out


def test_all_writes_every_experiment_with_the_papers_figures(out):
    assert not (out / "benchmark").exists()  # `all` is the paper's study; the benchmark runs on its own
    for name in ALL:
        d = out / name
        assert (d / f"{name}.csv").is_file() and (d / f"{name}.md").is_file(), name
        md = (d / f"{name}.md").read_text()
        assert "python -m atc_torchrl experiments " + name in md and "budget tiny" in md
    for name, png in [("convergence", "curves_A.png"), ("scaling", "scaling.png"), ("actions", "actions.png"),
                      ("transfer", "curves_s0.png")]:
        assert (out / name / png).stat().st_size > 1000, png

    perf = rows(out / "performance" / "performance.csv")
    policies = {r["policy"] for r in perf}
    assert {"D2MAV-A s0", "random", "hold"} <= policies and "mvp" not in policies
    ours = [r for r in perf if r["policy"] == "D2MAV-A s0" and r["weights"] == "last.pt"]
    assert {(r["convention"], r["mode"]) for r in ours} == {(c, m) for c in ("project", "paper")
                                                           for m in ("greedy", "sampled")}
    assert all(0 <= float(r["score_mean"]) <= 6 and r["paper_mean"] == "29.99" for r in ours)
    md = (out / "performance" / "performance.md").read_text()
    assert "29.99 ± 0.141 (30)" in md and "17.77 ± 2.86 (18)" in md  # D2MAV-A's and Random's on case A
    assert "psi = 0 (the paper: none" in md

    conv = rows(out / "convergence" / "convergence.csv")
    assert [(r["variant"], r["case"], r["paper_episodes"]) for r in conv] == [("d2mav_a", "A", "3994")]
    assert int(conv[0]["episodes"]) >= TINY.episodes["A"] and "3,994" in (out / "convergence" / "convergence.md").read_text()

    scaling = rows(out / "scaling" / "scaling.csv")
    assert {(r["aircraft"], r["mode"]) for r in scaling} == {(n, m) for n in ("4", "8") for m in ("greedy", "sampled")}
    for r in scaling:
        assert float(r["normalised_score"]) == pytest.approx(float(r["score_mean"]) / int(r["aircraft"]))

    actions = rows(out / "actions" / "actions.csv")
    assert {(r["variant"], r["psi"]) for r in actions} == {("d2mav_a", "0.001"), ("d2mav", "0.0")}
    for r in actions:
        assert sum(float(r[a]) for a in ("decelerate", "hold", "accelerate")) == pytest.approx(1, abs=1e-3)
        assert 0 <= float(r["speed_manoeuvres_per_aircraft"]) <= float(r["speed_changes_per_aircraft"])

    transfer = rows(out / "transfer" / "transfer.csv")
    assert {(r["start"], r["paper_episodes"]) for r in transfer} == {("scratch", "37172"), ("from C", "908"),
                                                                     ("from C, lr 3e-4", "908")}
    tuned = json.loads((out / "runs" / "d2mav_a_D_s0_fromC_lr3e-4" / "result.json").read_text())
    assert "algo.lr=3e-4" in tuned["job"]["overrides"] and tuned["job"]["after"] == "d2mav_a_C_s0"
    init = json.loads((out / "runs" / "d2mav_a_D_s0_fromC" / "result.json").read_text())
    assert init["job"]["after"] == "d2mav_a_C_s0"
    assert "initialised the network from" in (out / "runs" / "d2mav_a_D_s0_fromC" / "train.log").read_text()

    referee = rows(out / "referee" / "referee.csv")
    if bluesky_installed():
        flown = {r["simulator"]: r for r in referee if r["policy"] == "D2MAV-A"}
        assert set(flown) == {"bluesky", "vector"} and flown["bluesky"]["bluesky_cd_los_pairs_per_episode"] != ""
    else:
        assert "not installed" in (out / "referee" / "referee.md").read_text()


def test_rerun_skips_done_jobs_and_resumes_an_interrupted_one(out, project_log):
    runs = out / "runs"
    kept = (runs / "d2mav_a_A_s0" / "result.json").stat().st_mtime_ns
    interrupted = runs / "d2mav_A_s0"
    before = json.loads((interrupted / "result.json").read_text())
    (interrupted / "result.json").unlink()  # as if the run had stopped after its last checkpoint
    assert main(["actions", *ARGS, "--threads", "2", "--out", str(out)]) == 0  # the last --threads counts
    text = project_log.text
    assert "job d2mav_a_A_s0: done" in text and "skipped" in text
    threads = 2
    assert f"job d2mav_A_s0: resumed from {interrupted / 'checkpoints' / 'last.pt'} ({threads} torch thread" in text
    assert (runs / "d2mav_a_A_s0" / "result.json").stat().st_mtime_ns == kept  # not trained again
    after = json.loads((interrupted / "result.json").read_text())
    # counters continue from last.pt: one more iteration (a restart would redo the same 'before' iterations)
    assert after["iterations"] == before["iterations"] + 1 and after["episodes"] >= before["episodes"]
    assert after["job"] == before["job"] and "threads=1" in after["job"]["overrides"]  # a speed: the same job
    assert f"threads: {threads}\n" in (interrupted / "config.yaml").read_text()  # the resumed leg ran with them
    stamp = json.loads((out / "evals" / "d2mav_A_s0_last_project" / "args.json").read_text())
    assert stamp["source_iterations"] == after["iterations"]  # its evaluation was played again on the new weights


def test_a_moved_output_folder_keeps_its_evaluations(out, tmp_path, monkeypatch, project_log):
    """Another clone, or the default relative experiments/: the evaluations made under the old path stay current
    (none runs again) and the report finds them. The copy, as a clone, holds no training state (checkpoints/):
    the done jobs' weights/ are what the report and the evaluations read."""
    shutil.copytree(out, tmp_path / "moved", ignore=shutil.ignore_patterns("checkpoints"))
    monkeypatch.chdir(tmp_path)
    assert main(["performance", *ARGS, "--out", "moved", "--no-train"]) == 0
    assert "evaluations to run" not in project_log.text
    ours = lambda folder: [(r["policy"], r["convention"], r["mode"], r["score_mean"])  # noqa: E731
                           for r in rows(folder / "performance" / "performance.csv")]
    assert ours(tmp_path / "moved") == ours(out) and all(r[3] != "" for r in ours(out))
    assert "checkpoint=moved/runs/d2mav_a_A_s0/weights/last.pt" in (tmp_path / "moved" / "performance" /
                                                                     "performance.md").read_text()


@pytest.mark.parametrize("argv, says", [
    (["nope"], "invalid choice: 'nope'"),
    (["performance", "--cases", "A,E"], "'E' is not one of A, B, C"),
    (["scaling", "--variants", "d2mav_x"], "'d2mav_x' is not one of"),
    (["ship", "only_one_path"], "ship takes two paths"),
    (["performance", "--no-train", "--report-only"], "not allowed with argument --no-train"),
    (["performance", "--threads", "0"], "--threads 0: must be at least 1"),
])
def test_bad_input_is_one_error_line_and_exit_2(argv, says, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("error:") and says in err[0]


def test_ship_writes_a_weights_only_file_the_evaluation_loads(out, tmp_path, capsys):
    from atc_torchrl.commands.evaluate import main as evaluate

    dest = tmp_path / "policies" / "d2mav_a_case_A.pt"
    assert main(["ship", str(out / "runs" / "d2mav_a_A_s0"), str(dest)]) == 0
    row = capsys.readouterr().out.strip()
    assert row.startswith("| `d2mav_a_case_A.pt` | d2mav_a | A | `python train.py +case=A model=d2mav_a")
    payload = torch.load(dest, weights_only=True)
    assert set(payload) == {"format", "config", "loss", "counters", "tracker"}
    full = torch.load(out / "runs" / "d2mav_a_A_s0" / "checkpoints" / "last.pt", weights_only=True)
    assert {"optim", "rng", "env"} <= set(full) and dest.stat().st_size < (out / "runs" / "d2mav_a_A_s0" /
                                                                          "checkpoints" / "last.pt").stat().st_size
    assert all(torch.equal(payload["loss"][k], v) for k, v in full["loss"].items())
    assert evaluate([f"checkpoint={dest}", "episodes=2", "env.compile=false", f"out={tmp_path / 'eval'}",
                     "progress=false"]) == 0
    result = json.loads((tmp_path / "eval" / "result.json").read_text())
    assert result["model"] == "d2mav_a" and result["greedy"]["episodes"] == 2


def test_jobs_share_the_usable_cores_by_default():
    import os

    cores = len(os.sched_getaffinity(0))
    assert [job_threads(n) for n in (1, 2, cores + 1)] == [cores, max(1, cores // 2), 1]


def test_job_state_done_stale_resumable_and_an_extended_budget(tmp_path):
    from dataclasses import replace

    from atc_torchrl.experiments.budgets import BUDGETS, Options
    from atc_torchrl.experiments.jobs import job_state, run_dir, status_text, training_job
    from atc_torchrl.experiments.report import write_json

    tiny = BUDGETS["tiny"]
    opts = Options(tiny, tmp_path)
    more = Options(replace(tiny, episodes={**tiny.episodes, "A": 8}), tmp_path)
    job = training_job(opts, "d2mav", "A", 0)
    d = run_dir(tmp_path, job.name)
    assert job_state(tmp_path, job) == "new"
    (d / "checkpoints").mkdir(parents=True)
    (d / "checkpoints" / "last.pt").write_bytes(b"")
    assert job_state(tmp_path, job) == "resumable"
    write_json(d / "result.json", {"job": job.identity(), "episodes": 4, "converged_at_episode": None})
    assert job_state(tmp_path, job) == "done"
    assert job_state(tmp_path, training_job(more, "d2mav", "A", 0)) == "resumable"  # a raised budget extends it
    psi = Options(tiny, tmp_path, psi_baselines=0.001)
    assert training_job(psi, "d2mav", "A", 0).name == "d2mav_A_s0_psi0.001"  # other settings, another folder
    stale = replace(job, overrides=(*job.overrides, "algo.lr=1e-4"))
    assert job_state(tmp_path, stale) == "stale"
    assert status_text(opts, stale) == "its folder holds a run with other settings"
    assert status_text(opts, training_job(opts, "d2ma", "A", 0)) == "not started"
    write_json(d / "result.json", {"job": job.identity(), "episodes": 4, "converged_at_episode": 3})
    assert job_state(tmp_path, training_job(more, "d2mav", "A", 0)) == "done"  # converged: nothing to extend
    assert status_text(more, training_job(more, "d2mav", "A", 0)) == "3"  # and its cell says where it converged


def test_list_prints_each_experiment_its_budget_and_progress(out, capsys):
    assert main(["list", *ARGS, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for name in ALL:  # what `all` wrote; the benchmark is listed too, with its budget
        assert f"{name} " in text and str(out / name / f"{name}.md") in text
    assert "benchmark" in text and "held-out" in text
    assert "budget tiny" in text and "4 jobs (4 done)" in text  # transfer: C, D from scratch, D from C twice


def test_a_transfer_job_resumes_from_its_own_last_checkpoint(out, project_log):
    """A job started with init_from= resumes from its last.pt alone (train refuses resume= with init_from=)."""
    job = out / "runs" / "d2mav_a_D_s0_fromC"
    before = json.loads((job / "result.json").read_text())
    (job / "result.json").unlink()  # as if the session had ended mid-run
    assert main(["transfer", *ARGS, "--out", str(out)]) == 0
    assert f"job d2mav_a_D_s0_fromC: resumed from {job / 'checkpoints' / 'last.pt'}" in project_log.text
    assert "d2mav_a_D_s0_fromC: failed" not in project_log.text
    after = json.loads((job / "result.json").read_text())
    assert after["iterations"] == before["iterations"] + 1 and after["job"] == before["job"]


def test_no_train_evaluates_and_reports_what_is_done_and_trains_nothing(out, project_log):
    """--no-train: done jobs are evaluated and reported, the others shown as far as they are (in training:
    episodes so far and rolling score, or not started), and none of them trains or gets a folder."""
    runs = out / "runs"
    result = runs / "d2mav_A_s0" / "result.json"
    saved = result.read_text()
    result.unlink()  # d2mav on A: stopped mid-way (its last.pt holds its episodes)
    argv = ["--budget", "tiny", "--jobs", "1", "--cases", "A", "--variants", "d2mav_a,d2mav,d2ma", "--no-train",
            "--out", str(out)]
    try:
        assert main(["performance", *argv]) == 0
        assert main(["convergence", *argv]) == 0
        scores = torch.load(runs / "d2mav_A_s0" / "checkpoints" / "last.pt", weights_only=True)["tracker"]["stats"]
        n = len(scores["score"])
        rolling = scores["score"][-TINY.window:].double().mean().item()
        pending = f"in training: {n:,} of {TINY.episodes['A']} episodes (rolling {rolling:.2f})"
        assert f"job d2mav_A_s0: {pending}; not trained (--no-train)" in project_log.text
        assert "job d2ma_A_s0: not started; not trained (--no-train)" in project_log.text
        assert not result.exists() and not (runs / "d2ma_A_s0").exists()
        assert not list((out / "evals").glob("d2ma_A_s0*"))
        perf = (out / "performance" / "performance.md").read_text()
        assert f"| D2MAV s0: {pending} |" in perf and "| D2MA s0: not started |" in perf
        assert "| D2MAV-A s0 |" in perf  # the done job, evaluated
        conv = (out / "convergence" / "convergence.md").read_text()
        assert f"| D2MAV s0 | {pending} | 80,398 |" in conv and "| D2MA s0 | not started |" in conv
    finally:
        result.write_text(saved)


def test_report_only_writes_the_reports_and_runs_nothing(tmp_path):
    assert main(["scaling", *ARGS, "--report-only", "--out", str(tmp_path)]) == 0
    md = (tmp_path / "scaling" / "scaling.md").read_text()
    assert "| A | 0 | 4 | — |" in md  # nothing evaluated: dashes
    assert not (tmp_path / "runs").exists() and not (tmp_path / "evals").exists()


def test_bluesky_evaluations_do_not_depend_on_jobs(tmp_path):
    """The referee's and MVP's evaluations play one stream in one process whatever --jobs: the same
    arguments (so the same episodes, and a result done with --jobs 1 is current for --jobs 2)."""
    from dataclasses import replace

    from atc_torchrl.experiments import performance, referee
    from atc_torchrl.experiments.budgets import BUDGETS, Options

    one = Options(BUDGETS["full"], tmp_path, jobs=1, mvp=True)
    two = replace(one, jobs=2)
    for mod in (referee, performance):
        assert [(e.label, e.argv) for e in mod.evals(one)] == [(e.label, e.argv) for e in mod.evals(two)], mod
    assert all("workers=1" in e.argv for e in referee.evals(two))


def test_convergence_over_seeds_gives_each_seed_and_their_median(out):
    """With several seeds: a row per seed that ran, the median of the finished ones, and no rows for the
    seeds of a variant that never ran; a later seed's case that never ran is a dash."""
    argv = ["--budget", "tiny", "--jobs", "1", "--cases", "A", "--seeds", "0,1", "--out", str(out)]
    assert main(["convergence", *argv, "--variants", "d2mav_a"]) == 0  # trains seed 1 (seed 0 is done)
    assert main(["convergence", *argv, "--variants", "d2mav_a,d2ma", "--cases", "A,B", "--report-only"]) == 0
    md = (out / "convergence" / "convergence.md").read_text()
    results = [json.loads((out / "runs" / f"d2mav_a_A_s{s}" / "result.json").read_text()) for s in (0, 1)]
    each = [r["converged_at_episode"] or float("inf") for r in results]
    assert "| D2MAV-A s0 |" in md and "| D2MAV-A s1 |" in md
    s1_row = next(line for line in md.splitlines() if line.startswith("| D2MAV-A s1 |"))
    assert s1_row.count("| — |") == 1 and "not started" not in s1_row  # seed 1 ran A only: B is a dash
    median_row = next(line for line in md.splitlines() if line.startswith("| D2MAV-A, median of the seeds |"))
    assert "(2 seeds: " in median_row
    if all(e != float("inf") for e in each):
        assert f"| {sum(each) / 2:,.0f} (2 seeds" in median_row
    assert "| D2MA s0 | not started |" in md and "D2MA s1" not in md and "D2MA, median" not in md
