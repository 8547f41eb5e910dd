"""`python -m atc_torchrl evaluate`: a trained checkpoint, or a scripted policy, on fresh episodes. A Hydra
app (Hydra's override grammar; the schema is `EvalConfig` in commands/evaluate_config.py, the environment
is the training schema `EnvConfig`; Hydra's settings: conf/commands/evaluate.yaml).

    python -m atc_torchrl evaluate checkpoint=runs/<date>/<run>/checkpoints/best.pt   # greedy and sampled
    python -m atc_torchrl evaluate checkpoint=PATH case=C aircraft=50 episodes=200 mode=sampled
    python -m atc_torchrl evaluate policy=hold case=B            # the scripted policies need no checkpoint
    python -m atc_torchrl evaluate policy=rules case=C           # the rule-based scheduler (models/rules.py)
    python -m atc_torchrl evaluate policy=mvp simulator=bluesky case=A episodes=20   # BlueSky's MVP, speed only
    python -m atc_torchrl evaluate checkpoint=PATH env.los_mode=instant_relevant env.compile=false
    python -m atc_torchrl evaluate checkpoint=PATH simulator=bluesky episodes=20 export_scn=episode.scn
    python -m atc_torchrl evaluate -m checkpoint=a.pt,b.pt case=A,B                  # a Hydra sweep

A checkpoint is evaluated in both modes by default (mode=both): greedy (argmax of the logits) and sampled
(actions drawn from them), on the same fresh episodes (the same eval seed stream: the first num_envs episodes
are the same traffic in both, later ones come from that stream in the order episodes end), a paired
comparison; mode=greedy or mode=sampled plays one (greedy=true|false is the old spelling of those two). A
scripted policy (policy=NAME, models/registry.py) has one mode. The environment is the checkpoint's (the
default EnvConfig for scripted policies), with `case`, `aircraft`, `simulator` and any `env.FIELD=value`
given here on top. Prints a table on stderr (a column per mode) and the result JSON as the last stdout line
(also <out>/result.json): the settings, `modes` (the modes played) and one summary per mode under its name
("greedy", "sampled", or "scripted"); the per-episode statistics go to <out>/episodes.csv (a row per mode
and episode). A bad argument, an unreadable checkpoint or an unwritable out folder prints one `error: ...`
line and exits with code 2; a failure while writing the results exits with 1 (commands/app.py).
"""

from __future__ import annotations

import csv
import logging
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch
from omegaconf import DictConfig

from atc_torchrl.commands.app import CONF, compose_config, exit_code, make_out_dir, run_command
from atc_torchrl.commands.evaluate_config import EvalConfig
from atc_torchrl.commands.policy_source import env_config, load_source
from atc_torchrl.config import require_device, typed
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import WriteError
from atc_torchrl.sim.capacity import capacity_lines
from atc_torchrl.sim.scenario import per_hour, traffic_range

log = logging.getLogger("atc_torchrl")
CONFIG_DIR = CONF / "commands"  # evaluate.yaml: the schema plus Hydra's settings for this command
INTERRUPTED = ("rerun the same command to go on (an evaluation of one episode at a time, BlueSky's, resumes "
               "after its last finished episode)")



def _capacity(lines: list) -> str:
    """Demand over capacity in a line: the first place, and how many more (the JSON lists them all)."""
    if not lines:
        return "within capacity (routes, merges and crossings)"
    more = f" (and {len(lines) - 1} more places: result.json 'capacity')" if len(lines) > 1 else ""
    return f"OVER: {lines[0]}{more}"


def _traffic(r) -> str:
    """The traffic as the user set it and in aircraft an hour per route."""
    lo, hi = r["arrivals_per_hour_per_route"]
    return (f"{r['traffic']}x ({lo:g} aircraft/h per route)" if lo == hi else
            f"{r['traffic'][0]}-{r['traffic'][1]}x per episode ({lo:g}-{hi:g} aircraft/h per route)")

def run(cfg: DictConfig, overrides: list[str]) -> dict:
    """Build the policy and environment, play each mode, report. Returns the result dict (already emitted)."""
    from atc_torchrl.evaluation.evaluate import evaluate_policy, mode_policy
    from atc_torchrl.evaluation.partial import file_digest
    from atc_torchrl.utils.report import emit_result

    opts: EvalConfig = typed(EvalConfig, cfg)
    require_device(opts.device)
    if opts.greedy is not None:
        log.warning("greedy=%s is deprecated: it means mode=%s (mode=both plays the two side by side)",
                    str(opts.greedy).lower(), opts.mode)
    source = load_source(opts)
    seed = source.seed
    if source.net is not None:
        policies = {m: mode_policy(source.net, m, seed) for m in opts.modes}  # sampled: the stream "eval/actions"
        counters = source.payload.get("counters", {}) or {}
        what = {"policy": "checkpoint", "checkpoint": str(opts.checkpoint), "model": source.train_cfg.model.name,
                "trained_iterations": int(counters.get("iteration", 0)),
                "trained_agent_steps": int(counters.get("agent_steps", 0))}
    else:
        policies = {"scripted": source.scripted_policy("eval")}
        what = {"policy": opts.policy, "checkpoint": None, "model": None}
    torch.set_num_threads(opts.threads)
    env = env_config(source, opts, cfg, overrides)  # a bad combination fails here, before any work
    out = Path(opts.out) if opts.out else default_out(opts, env.case, env.aircraft)
    make_out_dir(out)  # before playing: an hour of BlueSky episodes is never lost to an unwritable folder
    if opts.export_scn:
        make_out_dir(Path(opts.export_scn).parent, "export_scn")

    modes = opts.modes
    log.info("evaluating %s on case %s, %d aircraft, %d episodes (%s), seed %d",
             what["checkpoint"] or f"the {what['policy']} policy", env.case, env.aircraft, opts.episodes,
             " and ".join(modes) + (", the same episodes" if len(modes) > 1 else ""), seed)
    summaries, raws = {}, {}
    identity = {"policy": what["policy"], "model": what["model"], "seed": seed,
                "checkpoint_sha256": file_digest(opts.checkpoint) if opts.checkpoint else None}
    partials = {m: out / f"partial_{m}.pt" for m in modes}  # written only by one-episode-stream evaluations
    for m in modes:
        resume = (partials[m], {**identity, "mode": m}) if opts.resume else None
        summaries[m], raws[m] = evaluate_policy(policies[m], env, opts.episodes, opts.num_envs, seed,
                                                device=opts.device, progress=opts.progress, workers=opts.workers,
                                                desc=f"eval {m}" if m != "scripted" else "eval", resume=resume)
    first = summaries[modes[0]]
    write_episodes(out / "episodes.csv", raws, first["episodes"])
    lo, hi = traffic_range(env.traffic)
    traffic = {"traffic": env.traffic, "arrivals_per_hour_per_route": [
        round(per_hour(env.arrival_min_s, env.arrival_max_s, x), 2) for x in (lo, hi)]}
    traffic["capacity"] = capacity_lines(env)  # demand over what routes, merges and crossings pass (sim/capacity.py)
    result = {**what, "case": env.case, "aircraft": env.aircraft, **traffic, "seed": seed, "modes": modes,
              "episodes": first["episodes"], "eval_seed": first["eval_seed"], "simulator": first["simulator"],
              **summaries, "out": str(out)}
    if opts.export_scn:  # the first mode's policy: greedy when both are played
        result["scenario"] = {"mode": modes[0], **export_scenario(policies[modes[0]], env, opts, seed, what)}
    print_table(result)
    result = emit_result(result, out)
    for path in partials.values():  # the result is written: the episodes saved on the way are in it
        for f in out.glob(path.name + "*"):
            f.unlink()
    return result


def default_out(opts: EvalConfig, case: str, aircraft: int) -> Path:
    tag = f"{Path(str(case)).stem}_{aircraft}"
    if opts.policy is not None:
        return Path("runs") / "eval" / opts.policy / tag
    ck = Path(opts.checkpoint).resolve()
    run_dir = ck.parent.parent if ck.parent.name == "checkpoints" else ck.parent
    return run_dir / "eval" / (tag if opts.mode == "both" else f"{tag}_{opts.mode}")


def export_scenario(policy, env_cfg: EnvConfig, opts: EvalConfig, seed: int, what: dict) -> dict:
    """One more episode (its own seed stream) written as a BlueSky scenario -> path and its statistics."""
    from atc_torchrl import make_env
    from atc_torchrl.evaluation.scenario_export import export_episode
    from atc_torchrl.utils.seeding import derive_seed

    env_seed = derive_seed(seed, "eval/scenario")
    env = make_env(seed=env_seed, device=opts.device, num_envs=1, **asdict(env_cfg))
    desc = (f"policy {what['checkpoint'] or what['policy']}, case {env_cfg.case}, {env_cfg.aircraft} "
            f"aircraft, {env_cfg.simulator} simulator, {env_cfg.performance} performance, env seed {env_seed}")
    path, stats = export_episode(env, policy, opts.export_scn, desc)
    log.info("scenario written to %s (score %d, %d LOS pairs)", path, stats["score"], stats["los_pairs"])
    return {"path": path, "env_seed": env_seed, **stats}


def write_episodes(path: Path, raws: dict, n: int):
    """One row per mode and episode: mode, episode (0..n-1 in each mode), the per-episode statistics."""
    first = next(iter(raws.values()))
    keys = [k for k in first if isinstance(first[k], list) and len(first[k]) == n and k != "actions"]
    try:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["mode", "episode", *keys])
            for mode, raw in raws.items():
                for i in range(n):
                    w.writerow([mode, i, *(raw[k][i] for k in keys)])
    except OSError as exc:
        raise WriteError(f"cannot write {path}: {exc.strerror or exc}") from None


def print_table(r: dict):
    """The settings, then a column per mode."""
    modes = r["modes"]
    s = [r[m] for m in modes]

    def each(fmt):
        return [fmt(x) for x in s]

    same = ", the same episodes in each mode" if len(modes) > 1 else ""
    rows = [
        ("policy", [r["checkpoint"] or r["policy"]]),
        ("setting", [f"case {r['case']}, {r['aircraft']} aircraft, {r['episodes']} episodes{same}, seed {r['seed']}, "
                     f"{r['simulator']} simulator, traffic {_traffic(r)}"]),
        ("capacity", [_capacity(r.get("capacity", []))]),
        *([("", modes)] if modes != ["scripted"] else []),
        ("score", each(lambda x: f"{x['score_mean']:.3f} +- {x['score_std']:.3f}")),
        ("score median", each(lambda x: f"{x['score_median']:g}")),
        *_sector_rows(s, each),
        ("safe", each(lambda x: f"{_num(x['safe_pct'], '.1f')}% of aircraft (goal reached, no LOS)")),
        ("LOS / episode", each(lambda x: f"{x['los_aircraft_per_episode']:.3f} aircraft, "
                                         f"{x['los_pairs_per_episode']:.3f} pairs")),
        ("LOS / 100 aircraft", each(lambda x: _num(x["los_per_100_aircraft"], ".2f"))),
        *([("BlueSky CD", each(lambda x: f"{x['bluesky_cd_los_aircraft_per_episode']:.3f} aircraft, "
                                         f"{x['bluesky_cd_los_pairs_per_episode']:.3f} pairs"))]
          if "bluesky_cd_los_pairs_per_episode" in s[0] else []),
        ("actions d/h/a", each(lambda x: "/".join(f"{100 * x['action_fraction'][a]:.1f}"
                                                 for a in ("decelerate", "hold", "accelerate")) + " %")),
        ("speed changes", each(lambda x: f"{x['speed_changes_per_aircraft']:.3f} per aircraft, "
                                         f"{x['speed_changes_per_episode']:.2f} per episode" + _source(x))),
        ("manoeuvres", each(lambda x: "not counted (resumed from an older partial evaluation)"
                            if x["speed_manoeuvres_per_aircraft"] is None
                            else f"{x['speed_manoeuvres_per_aircraft']:.3f} per aircraft (runs of one advisory)")),
        ("delay", each(lambda x: f"{_num(x['delay_s_per_aircraft'], '+.1f')} s per aircraft (against its entry speed)")),
        ("work proxy", each(lambda x: f"{_num(x['work_proxy_per_aircraft'], '.1f')} kt of |TAS change| per aircraft")),
        ("run", each(lambda x: f"{x['agent_steps']} agent-steps, {x['wall_s']:.1f} s")),
        ("out", [r["out"]]),
    ]
    if "bluesky_cd_los_pairs_per_episode" in s[0]:  # what the referee's numbers are
        rows.append(("", ["BlueSky CD: its own detection, 1 s checks, 3 nm zone, per episode"]))
    width = max(len(k) for k, _ in rows)
    col = max(len(v) for _, vals in rows if len(vals) == len(modes) > 1 for v in vals) + 3 if len(modes) > 1 else 0
    lines = [f"  {k:<{width}}  " + ("".join(f"{v:<{col}}" for v in vals).rstrip() if len(vals) > 1 else vals[0])
             for k, vals in rows]
    sys.stderr.write("\r" + "\n".join(line.rstrip() for line in lines) + "\n")  # \r: after tqdm
    sys.stderr.flush()


SECTOR_ROWS = 8  # a mix of more sectors prints one summary line (result.json's per_sector holds them all)


def _num(v, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def _source(x) -> str:
    return " (BlueSky's commanded speeds)" if x.get("speed_changes_from", "advisories") != "advisories" else ""


def _sector_rows(s: list, each) -> list:
    """A row per sector of a mix (up to SECTOR_ROWS sectors), else one line of the spread over sectors."""
    if "per_sector" not in s[0]:
        return []
    names = [k for k, v in s[0]["per_sector"].items() if v["episodes"]]
    if len(names) > SECTOR_ROWS:
        def spread(x):
            scores = [v["score_mean"] for v in x["per_sector"].values() if v["episodes"]]
            safe = [v["safe_pct"] for v in x["per_sector"].values() if v["episodes"]]
            return (f"{len(scores)} sectors: score {min(scores):.2f}-{max(scores):.2f}, safe "
                    f"{min(safe):.1f}-{max(safe):.1f}% (each: per_sector in result.json)")
        return [("by sector", each(spread))]

    def line(v):
        return (f"score {v['score_mean']:.2f} ({v['episodes']} ep.), safe {_num(v['safe_pct'], '.1f')}%, "
                f"LOS/100 {_num(v['los_per_100_aircraft'], '.1f')}, man. "
                f"{_num(v['speed_manoeuvres_per_aircraft'], '.2f')}, delay {_num(v['delay_s_per_aircraft'], '+.1f')} s")
    return [(f"sector {k}", each(lambda x, k=k: line(x["per_sector"][k]))) for k in names]


# ----- entry points ----------------------------------------------------------------------------------------
def _hydra_task(cfg: DictConfig):
    """The job of `-m` sweeps and Hydra's flags: the same run, overrides as Hydra parsed them."""
    from hydra.core.hydra_config import HydraConfig

    try:
        run(cfg, list(HydraConfig.get().overrides.task))
    except (Exception, KeyboardInterrupt) as exc:
        code = exit_code(exc, INTERRUPTED)
        if code is None:
            raise
        sys.exit(code)


def _sweep(argv: list[str]):
    """-m sweeps, --cfg, ...: Hydra runs the jobs."""
    import hydra

    sys.argv = [sys.argv[0], *argv]
    hydra.main(config_path=str(CONFIG_DIR), config_name="evaluate", version_base="1.3")(_hydra_task)()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    t0 = time.perf_counter()

    def task(cfg, overrides):
        run(cfg, overrides)
        log.info("evaluation done in %.1f s", time.perf_counter() - t0)

    return run_command(argv, __doc__, EvalConfig, "EvalConfig in atc_torchrl/commands/evaluate_config.py",
                       lambda a: compose_config(a, "evaluate", CONFIG_DIR), task, sweep=_sweep,
                       interrupted=INTERRUPTED)


if __name__ == "__main__":
    sys.exit(main())
