"""The benchmark (experiments/benchmark.py) on its tiny budget end to end: a JSON per task, the CSV, the
report with a table per density, the figures; a rerun plays nothing again; a result that does not read back
whole is played again, never reported. The full budget's tasks: every method on the same episodes."""

import csv
import json
import re

import pytest

from atc_torchrl.commands.experiments import main
from atc_torchrl.experiments import benchmark
from atc_torchrl.experiments.budgets import BUDGETS, Options

ARGS = ["benchmark", "--budget", "tiny", "--jobs", "1"]


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def played(log) -> list[str]:
    """The evaluations played, from the command's progress lines."""
    return sorted(label for r in log.records for label in re.findall(r" (benchmark/\S+): done: ", r.getMessage()))


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    assert main([*ARGS, "--out", str(out)]) == 0
    return out


def test_tiny_writes_a_json_per_task_the_csv_the_report_and_figures(out):
    opts = Options(BUDGETS["tiny"], out)
    ts = benchmark.tasks(opts)
    assert {t.method.name for t in ts} >= {"hold", "rules"} and {t.pool.tag for t in ts} == {"heldout", "A"}
    for t in ts:
        r = json.loads((out / "evals" / t.ev.label / "result.json").read_text())
        assert benchmark.complete(r, t), t.ev.label
    table = rows(out / "benchmark" / "benchmark.csv")
    sectors = {r["sector"] for r in table}
    assert sectors == {"gen-100000", "gen-100001", "A"}
    assert {(r["method"], r["sector"]) for r in table} == {(m, s) for m in {t.method.name for t in ts} for s in sectors}
    assert all(0 <= float(r["safe_pct"]) <= 100 and r["traffic"] == "2" for r in table)
    md = (out / "benchmark" / "benchmark.md").read_text()
    assert "budget tiny" in md and "## Traffic 2x" in md and "### Held-out generated sectors (2)" in md
    assert "python -m atc_torchrl experiments benchmark" in md and f"{len(ts)} of {len(ts)} evaluations done" in md
    for png in ("score_vs_traffic.png", "manoeuvres_vs_score.png"):
        assert (out / "benchmark" / png).stat().st_size > 1000, png


def test_a_rerun_plays_nothing_again(out, project_log):
    before = (out / "benchmark" / "benchmark.csv").read_text()
    assert main([*ARGS, "--out", str(out)]) == 0
    assert played(project_log) == [] and (out / "benchmark" / "benchmark.csv").read_text() == before


def test_a_result_that_does_not_read_back_whole_is_played_again(out, project_log):
    d = out / "evals" / "benchmark"
    cut, partial = d / "rules" / "A_2x" / "result.json", d / "hold" / "A_2x" / "result.json"
    good = {p: json.loads(p.read_text()) for p in (cut, partial)}
    cut.write_text(cut.read_text()[:100])  # not JSON: not current
    partial.write_text(json.dumps({"case": "A", "modes": ["scripted"]}))  # JSON, but no summary: must not be reported
    assert main([*ARGS, "--out", str(out)]) == 0
    assert played(project_log) == ["benchmark/hold/A_2x", "benchmark/rules/A_2x"]
    assert project_log.text.count("unreadable or incomplete; it is played again") == 2
    for p, r in good.items():  # the same episodes again
        assert json.loads(p.read_text())["scripted"]["score_mean"] == r["scripted"]["score_mean"]


def test_the_full_budget_plays_every_method_on_the_same_episodes(tmp_path):
    opts = Options(BUDGETS["full"], tmp_path)
    ts = benchmark.tasks(opts)
    vector = [t for t in ts if not t.method.bluesky]
    cells = {}
    for t in vector:  # a pool at a traffic: one argument list apart from the policy
        same = [a for a in t.ev.argv if not a.startswith(("policy=", "checkpoint=", "mode="))]
        cells.setdefault((t.pool.case, t.traffic), set()).add(tuple(same))
    assert all(len(v) == 1 for v in cells.values()) and len(cells) == (20 + 3) * 3  # 20 held-out, A, B, C x 1-3x
    heldout = [t for t in vector if t.pool.group == "held-out"]
    assert {t.pool.case for t in heldout} == {f"generated:{s}" for s in range(100000, 100020)}
    assert all(t.episodes == 200 and f"num_envs={t.episodes}" in t.ev.argv for t in vector)  # each env: its first
    names = {t.method.name for t in vector}
    assert {"hold", "random", "rules", "d2mav_a_case_D_seed0"} <= names
    assert all("mode=both" in t.ev.argv for t in vector if t.method.modes != ("scripted",))
    mvp = {(t.pool.tag, t.traffic, t.episodes) for t in ts if t.method.bluesky}
    assert mvp in (set(), {(s, x, 20) for s in ("gen-100000", "gen-100001", "C") for x in (1, 2, 3)})


def test_quick_is_the_benchmarks_budget_only(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["performance", "--budget", "quick"])
    assert exc.value.code == 2 and "the benchmark's budget only" in capsys.readouterr().err
