"""Sweeps: job folder names that show the swept values, the summary across jobs, the launcher configs."""

import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import atc_torchrl.config  # noqa: F401  the schemas conf/config.yaml composes
from atc_torchrl.commands.sweep_summary import FILES, find_jobs, summarize
from atc_torchrl.commands.sweeps import job_name, main, short_value

ROOT = Path(__file__).resolve().parents[1]
# The smallest jobs that finish episodes: a tiny network, short arrival gaps, two streams of 64 steps (about
# 2-3 iterations until 2 episodes have ended)
TINY = ["env.aircraft=4", "env.arrival_min_s=36", "env.arrival_max_s=60", "model.enc_dim=16", "model.hidden_dim=32",
        "collector.parallel_episodes=2", "collector.steps=64", "train.episodes=2", "env.compile=false",
        "checkpoint.select_episodes=0", "train.eval_episodes=0", "logger.wandb.enabled=false", "threads=1"]


def installed(module: str) -> bool:
    """Whether a module can be imported; find_spec of a dotted name raises when its parent package is absent
    (hydra_plugins exists only once some Hydra plugin is installed)."""
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


PLUGINS = {name: installed(f"hydra_plugins.{name}") for name in ("hydra_submitit_launcher", "hydra_optuna_sweeper")}
needs_optuna = pytest.mark.skipif(not PLUGINS["hydra_optuna_sweeper"],
                                  reason="hydra-optuna-sweeper is not installed (pip install -e '.[optuna]')")


def train(*args, timeout=180):
    return subprocess.run([sys.executable, "train.py", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def multirun_in_process(monkeypatch, *args):
    """`python train.py -m ARGS` in this process: Hydra's basic launcher runs the jobs in the launching process
    anyway, so only the interpreter start is saved (the 2x2 sweep below is the real-process one). Hydra's own
    logging setup (a stdout handler on the root logger) is undone after it, for the tests that follow."""
    import logging

    from hydra.core.global_hydra import GlobalHydra

    from atc_torchrl.commands.train import main as train_main

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    monkeypatch.setattr(sys, "argv", ["train.py", "-m", *args])
    GlobalHydra.instance().clear()
    try:
        train_main(str(ROOT / "conf"))
    finally:
        GlobalHydra.instance().clear()
        root.handlers[:] = handlers
        root.setLevel(level)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_names_keep_the_values_short_and_safe():
    assert short_value("0.000770949948558") == "7.71e-4"  # an optuna sample: 3 significant digits
    assert [short_value(v) for v in ("0.0001", "0.95", "300.0", "12", "d2mav", "a/b c")] == \
        ["1e-4", "0.95", "300", "12", "d2mav", "a-b-c"]
    assert job_name(0, ["+case=A", "threads=1", "logger.wandb.mode=online", "~seed"], ["threads", "logger.*"]) == \
        "0_case=A,no-seed"
    assert job_name(4, ["threads=1"], ["threads"]) == "4"
    long = job_name(7, [f"env.key{i}=value{i}" for i in range(40)])
    assert len(long) <= 120 and long.startswith("7_env.key0=value0,") and "_h" in long
    assert long != job_name(7, [f"env.key{i}=value{i}" for i in range(41)])  # the hash keeps them apart


def test_a_2x2_sweep_names_its_jobs_by_their_values_and_ends_with_a_summary(tmp_path):
    r = train("-m", "+case=A,B", "algo.lr=1e-4,3e-4", *TINY, f"hydra.sweep.dir={tmp_path}")
    assert r.returncode == 0, r.stderr[-2000:]
    names = ["0_case=A,algo.lr=1e-4", "1_case=A,algo.lr=3e-4", "2_case=B,algo.lr=1e-4", "3_case=B,algo.lr=3e-4"]
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == names  # the constant TINY keys left out
    rows = read_csv(tmp_path / "summary.csv")
    assert [(r["job"], r["case"], r["algo.lr"], r["status"]) for r in rows] == \
        [("0", "A", "0.0001", "done"), ("1", "A", "0.0003", "done"), ("2", "B", "0.0001", "done"),
         ("3", "B", "0.0003", "done")]
    for row in rows:  # each row is its job's result.json
        result = json.loads((tmp_path / row["dir"] / "result.json").read_text())
        assert float(row["score_rolling"]) == pytest.approx(result["score_rolling"], rel=1e-3)
        assert int(row["episodes"]) == result["episodes"] >= 2
        job_cfg = yaml.safe_load((tmp_path / row["dir"] / "config.yaml").read_text())  # the values reached the run
        assert (result["case"], job_cfg["algo"]["lr"]) == (row["case"], float(row["algo.lr"]))
    md = (tmp_path / "summary.md").read_text()
    assert "| job | case | algo.lr | score_rolling |" in md and "| 3 | B | 3e-4 |" in md  # the varying keys only
    assert all(len(j.curve[0]) > 0 for j in find_jobs(tmp_path))  # every job's CSV episode log was read
    assert (tmp_path / "learning_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@needs_optuna
def test_an_optuna_sweep_names_trials_by_their_rounded_samples(tmp_path, monkeypatch):
    multirun_in_process(monkeypatch, "hydra/sweeper=score", "algo.lr=interval(1e-4,1e-3)", "hydra.sweeper.n_trials=2",
                        "+case=B", *TINY, f"hydra.sweep.dir={tmp_path}")
    jobs = find_jobs(tmp_path)
    assert [j.num for j in jobs] == [0, 1]
    for j in jobs:
        sampled = float(j.overrides["algo.lr"])
        assert 1e-4 <= sampled <= 1e-3 and j.result["status"] == "done"
        key, _, value = j.dir.name.partition("_")[2].partition("=")  # +case=B is constant: not in the name
        assert j.dir.name.partition("_")[0] == str(j.num) and key == "algo.lr"
        named = float(value)  # the sample to 3 significant digits
        assert named == pytest.approx(sampled, rel=5e-3) and float(f"{named:.3g}") == named
    assert "Optuna's best value" in (tmp_path / "summary.md").read_text()


def fake_job(sweep, num, overrides, result=None, curve=()):
    d = sweep / f"{num}_job"
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    (d / ".hydra" / "hydra.yaml").write_text(f"hydra:\n  job:\n    num: {num}\n")
    (d / ".hydra" / "config.yaml").write_text("env:\n  aircraft: 6\n")
    if result is not None:
        (d / "result.json").write_text(json.dumps(result))
    if curve:
        s = d / "csv" / d.name / "scalars"
        s.mkdir(parents=True)
        (s / "episodes.csv").write_text("".join(f"{i},{ep}\n" for i, (ep, _) in enumerate(curve, 1)))
        (s / "score_rolling.csv").write_text("".join(f"{i},{sc}\n" for i, (_, sc) in enumerate(curve, 1)))
    return d


def test_summary_of_job_folders_after_the_fact(tmp_path, capsys):
    result = {"score_rolling": 5.5, "converged_at_episode": 310, "wall_s": 12.5, "episodes": 400,
              "eval": {"greedy": {"score_mean": 5.9}, "sampled": {"score_mean": 5.7}}}
    fake_job(tmp_path, 1, ["algo.lr=0.0003", "seed=1"], dict(result, eval=None, converged_at_episode=None),
             curve=[(0, "nan"), (10, 2.0), (20, 3.0)])
    fake_job(tmp_path, 0, ["algo.lr=0.0001", "seed=1"], result, curve=[(5, 1.0), (15, 4.5)])
    fake_job(tmp_path, 2, ["algo.lr=0.001", "seed=1"])  # interrupted: no result.json, no CSV yet
    assert main(["summarize", str(tmp_path)]) == 0
    assert capsys.readouterr().out.split() == [str(tmp_path / f) for f in FILES]
    rows = read_csv(tmp_path / "summary.csv")
    assert [r["job"] for r in rows] == ["0", "1", "2"]  # by job number
    assert rows[0] | {"dir": ""} == {"job": "0", "dir": "", "algo.lr": "0.0001", "seed": "1", "status": "done",
                                     "score_rolling": "5.5", "converged_at_episode": "310", "eval_greedy": "5.9",
                                     "eval_sampled": "5.7", "wall_s": "12.5", "episodes": "400"}
    assert rows[1]["eval_greedy"] == "" and rows[1]["converged_at_episode"] == ""
    assert rows[2]["status"].startswith("no result.json") and rows[2]["score_rolling"] == ""
    jobs = find_jobs(tmp_path)
    assert [j.curve for j in jobs] == [((5.0, 15.0), (1.0, 4.5)), ((10.0, 20.0), (2.0, 3.0)), ((), ())]  # nan dropped
    md = (tmp_path / "summary.md").read_text()
    assert "3 jobs, 2 with a result. Common overrides: `seed=1`." in md
    assert "Best rolling score: job 0 (0_job), 5.5." in md and "| 2 | 1e-3 |" in md
    png = tmp_path / "learning_curves.png"
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 5000
    summarize(tmp_path)  # rebuilt in place
    assert len(read_csv(tmp_path / "summary.csv")) == 3


def test_a_bad_multirun_dir_is_one_error_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "atc_torchrl", "sweeps", "summarize", str(tmp_path / "missing")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout) == (2, "")
    assert r.stderr == f"error: {tmp_path / 'missing'} is not a folder: pass a sweep dir (hydra.sweep.dir, e.g. " \
                       "multirun/<date>/<time>)\n"


@pytest.mark.parametrize("args", [["summarize", "{empty}"], ["summarise", "{empty}"], []])
def test_an_empty_dir_or_a_wrong_command_is_one_error_line(tmp_path, capsys, args):
    (tmp_path / "empty" / "not_a_job").mkdir(parents=True)
    with pytest.raises(SystemExit) as exc:
        main([a.format(empty=tmp_path / "empty") for a in args])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and err.startswith("error: ")
    assert ("holds no sweep job" in err) if args[:1] == ["summarize"] else ("summarize MULTIRUN_DIR" in err)


def compose_hydra(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=True)


@pytest.mark.skipif(not all(PLUGINS.values()), reason=f"a plugin is not installed ({PLUGINS}): "
                    "pip install -e '.[launchers,optuna]'")
def test_the_slurm_launcher_composes_with_the_optuna_sweeper():
    cfg = compose_hydra("hydra/launcher=slurm", "hydra/sweeper=score", "threads=3", "collector.workers=2")
    assert cfg.hydra.launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert cfg.hydra.sweeper._target_.startswith("hydra_plugins.hydra_optuna_sweeper.")
    launcher = cfg.hydra.launcher  # resources per job: threads + workers cores, no GPU on a CPU run
    assert (launcher.cpus_per_task, launcher.gpus_per_node, launcher.timeout_min) == (5, 0, 240)
    from hydra.utils import instantiate

    assert instantiate(launcher).params["cpus_per_task"] == 5  # what submitit is given


def test_the_ray_launcher_config_composes_without_the_plugin():
    launcher = compose_hydra("hydra/launcher=ray", "threads=2").hydra.launcher  # hydra-ray-launcher: docs/sweeps.md
    assert launcher._target_ == "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher"
    assert dict(launcher.ray.remote) == {"num_cpus": 2, "num_gpus": 0, "max_calls": 1, "max_retries": 0}
