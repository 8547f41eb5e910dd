"""Evaluate a trained checkpoint, or a scripted floor, on fresh episodes: a Hydra app (Hydra's override
grammar; the schema is `EvalConfig` below, the environment is the training schema `EnvConfig`).

    python -m atc_torchrl.evaluate checkpoint=runs/<date>/<run>/checkpoints/best.pt   # greedy and sampled
    python -m atc_torchrl.evaluate checkpoint=PATH case=C aircraft=50 episodes=200 mode=sampled
    python -m atc_torchrl.evaluate policy=hold case=B            # the scripted floors need no checkpoint
    python -m atc_torchrl.evaluate policy=rules case=C           # the rule-based scheduler (models/rules.py)
    python -m atc_torchrl.evaluate policy=mvp simulator=bluesky case=A episodes=20   # BlueSky's MVP, speed only
    python -m atc_torchrl.evaluate checkpoint=PATH env.los_mode=instant_relevant env.compile=false
    python -m atc_torchrl.evaluate checkpoint=PATH simulator=bluesky episodes=20 export_scn=episode.scn
    python -m atc_torchrl.evaluate -m checkpoint=a.pt,b.pt case=A,B                  # a Hydra sweep

A checkpoint is evaluated in both modes by default (mode=both): greedy (argmax of the logits) and sampled
(actions drawn from them), on the same fresh episodes (the same eval seed stream: the first num_envs episodes
are the same traffic in both, later ones come from that stream in the order episodes end), a paired
comparison; mode=greedy or mode=sampled plays one (greedy=true|false is the old spelling of those two). A
scripted policy has one mode. The environment is the checkpoint's (the default EnvConfig for scripted
policies), with `case`, `aircraft`, `simulator` and any `env.FIELD=value` given here on top. Prints a table
on stderr (a column per mode) and the result JSON as the last stdout line (also <out>/result.json): the
settings, `modes` (the modes played) and one summary per mode under its name ("greedy", "sampled", or
"scripted"); the per-episode statistics go to <out>/episodes.csv (a row per mode and episode). A bad argument
or an unreadable checkpoint prints one `error: ...` line and exits with code 2.
"""

from __future__ import annotations

import csv
import logging
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from atc_torchrl.config import check_device, require_device, typed
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError, WriteError
from atc_torchrl.evaluation.evaluate import MODES

log = logging.getLogger("atc_torchrl")

SCRIPTED = ("random", "hold", "rules", "mvp")  # mvp: always-hold under BlueSky's MVP (simulator=bluesky only)
MODE_CHOICES = ("both", *MODES)


def check_policy_source(opts, counts, scripted):
    """The checks every command that plays one policy shares (evaluation, replay): the `counts` fields are
    positive integers, aircraft too when given, and exactly one of checkpoint= and policy= (one of `scripted`)."""
    for name in counts:
        v = getattr(opts, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{name} = {v!r}: must be a positive integer")
    if opts.aircraft is not None and opts.aircraft < 1:
        raise ConfigError(f"aircraft = {opts.aircraft!r}: must be a positive integer")
    if (opts.checkpoint is None) == (opts.policy is None):
        raise ConfigError("give either checkpoint=PATH (a trained policy) or policy=" + "|".join(scripted)
                          + " (a scripted reference)")
    if opts.policy is not None and opts.policy not in scripted:
        raise ConfigError(f"policy = {opts.policy!r}: choose one of {list(scripted)} (or give checkpoint=PATH)")


@dataclass
class EvalConfig:
    checkpoint: Optional[str] = None  # a .pt file written by train.py (its config gives network and env)
    policy: Optional[str] = None  # random | hold | rules | mvp: a scripted reference instead of a checkpoint
    case: Optional[str] = None  # A, B, C, D or a sector YAML path (default: the checkpoint's; A for scripted)
    aircraft: Optional[int] = None  # aircraft per episode (default: the checkpoint's)
    simulator: Optional[str] = None  # vector | bluesky (default: the checkpoint's); BlueSky's CD referees
    episodes: int = 200  # finished episodes to evaluate (in each mode)
    mode: str = "both"  # both | greedy (argmax of the logits) | sampled (actions drawn from them); scripted: both
    greedy: Optional[bool] = None  # deprecated: true = mode=greedy, false = mode=sampled
    num_envs: int = 50  # episodes side by side in one batched environment (at most `episodes`)
    workers: int = 1  # processes sharing the episodes (BlueSky: set it to your cores); worker w plays "eval/w"
    export_scn: Optional[str] = None  # PATH: also play one more episode (greedy when mode=both), as a BlueSky scenario
    seed: Optional[int] = None  # the run seed (default: the checkpoint's); episodes: derive_seed(seed, "eval")
    out: Optional[str] = None  # result folder (default <run dir>/eval/<case>_<aircraft>[_greedy|_sampled]/)
    threads: int = 1  # torch threads (evaluation batches are small; extra threads slow a loaded machine down)
    device: str = "cpu"
    progress: bool = True  # a progress bar on stderr
    resume: bool = True  # one episode at a time (BlueSky): go on from a stopped evaluation's out/partial_*.pt
    env: EnvConfig = field(default_factory=EnvConfig)  # only the fields given as env.FIELD=... apply

    def __post_init__(self):
        check_policy_source(self, ("episodes", "num_envs", "workers", "threads"), SCRIPTED)
        check_device(self.device, "device")
        if self.mode not in MODE_CHOICES:
            raise ConfigError(f"mode = {self.mode!r}: choose one of {list(MODE_CHOICES)}")
        if self.greedy is not None:  # the old spelling
            alias = "greedy" if self.greedy else "sampled"
            if self.mode not in ("both", alias):
                raise ConfigError(f"greedy={str(self.greedy).lower()} and mode={self.mode} disagree: greedy= is the "
                                  "old spelling of mode=greedy|sampled; give mode= only")
            self.mode = alias
        if self.policy is not None and self.mode != "both":
            given = f"greedy={str(self.greedy).lower()}" if self.greedy is not None else f"mode={self.mode}"
            raise ConfigError(f"{given}: the scripted policy {self.policy} has one mode only; leave it out")

    @property
    def modes(self) -> list[str]:
        """The modes to play, in the order of the table's columns."""
        if self.policy is not None:
            return ["scripted"]
        return list(MODES) if self.mode == "both" else [self.mode]


ConfigStore.instance().store(name="base_eval", node=EvalConfig)


# ----- the command ---------------------------------------------------------------------------------------
def env_overrides(overrides: list[str], cfg: DictConfig) -> dict:
    """The env fields given on the command line (env.a.b=...), with their composed (typed) values."""
    out = {}
    for o in overrides:
        key = o.lstrip("+~").split("=", 1)[0]
        if key.startswith("env."):
            out[key[4:]] = OmegaConf.to_container(cfg, resolve=True)["env"]
            for part in key[4:].split("."):
                out[key[4:]] = out[key[4:]][part]
    return out


def _set_path(d: dict, path: str, value):
    *parents, last = path.split(".")
    for p in parents:
        d = d.setdefault(p, {})
    d[last] = value


def run(cfg: DictConfig, overrides: list[str]) -> dict:
    """Build the policy and environment, play each mode, report. Returns the result dict (already emitted)."""
    from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
    from atc_torchrl.evaluation.evaluate import evaluate_policy, mode_policy
    from atc_torchrl.evaluation.partial import file_digest
    from atc_torchrl.evaluation.rollout import ConstantPolicy
    from atc_torchrl.models import RandomPolicy, RulesPolicy
    from atc_torchrl.utils.report import emit_result
    from atc_torchrl.utils.seeding import derive_seed

    opts: EvalConfig = typed(EvalConfig, cfg)
    require_device(opts.device)
    if opts.greedy is not None:
        log.warning("greedy=%s is deprecated: it means mode=%s (mode=both plays the two side by side)",
                    str(opts.greedy).lower(), opts.mode)
    if opts.checkpoint is not None:
        payload = load_checkpoint(opts.checkpoint)
        net, train_cfg = network_from_checkpoint(payload, opts.checkpoint)
        net = net.to(opts.device)
        seed = opts.seed if opts.seed is not None else train_cfg.seed
        policies = {m: mode_policy(net, m, seed) for m in opts.modes}  # sampled: the stream "eval/actions"
        env_cfg = asdict(train_cfg.env)
        counters = payload.get("counters", {}) or {}
        what = {"policy": "checkpoint", "checkpoint": str(opts.checkpoint), "model": train_cfg.model.name,
                "trained_iterations": int(counters.get("iteration", 0)),
                "trained_agent_steps": int(counters.get("agent_steps", 0))}
    else:
        seed = opts.seed if opts.seed is not None else 0
        policies = {"scripted": RandomPolicy(seed=derive_seed(seed, "eval/actions")) if opts.policy == "random"
                    else RulesPolicy() if opts.policy == "rules" else ConstantPolicy(1)}  # hold, mvp: always hold
        env_cfg = asdict(EnvConfig())
        what = {"policy": opts.policy, "checkpoint": None, "model": None}
    torch.set_num_threads(opts.threads)
    for path, value in env_overrides(overrides, cfg).items():
        _set_path(env_cfg, path, value)
    for key in ("case", "aircraft", "simulator"):
        if getattr(opts, key) is not None:
            env_cfg[key] = getattr(opts, key)
    if opts.policy == "mvp":  # BlueSky's MVP flies the speeds: the held aircraft get no SPD from us
        if env_cfg["simulator"] != "bluesky":
            raise ConfigError(f"policy=mvp is BlueSky's own conflict resolution (MVP, speed only): add "
                              f"simulator=bluesky (simulator is {env_cfg['simulator']!r})")
        env_cfg["bluesky"]["resolution"] = "mvp_speed"
    env = typed(EnvConfig, env_cfg)  # a bad combination fails here, before any work
    out = Path(opts.out) if opts.out else default_out(opts, env.case, env.aircraft)
    _make_dir(out)  # before playing: an hour of BlueSky episodes is never lost to an unwritable folder
    if opts.export_scn:
        _make_dir(Path(opts.export_scn).parent)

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
    result = {**what, "case": env.case, "aircraft": env.aircraft, "seed": seed, "modes": modes,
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


def _make_dir(path: Path):
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise WriteError(f"cannot create the output folder {path}: {exc.strerror or exc}; give out=<a writable "
                         "folder>") from None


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
                     f"{r['simulator']} simulator"]),
        *([("", modes)] if modes != ["scripted"] else []),
        ("score", each(lambda x: f"{x['score_mean']:.3f} +- {x['score_std']:.3f}")),
        ("score median", each(lambda x: f"{x['score_median']:g}")),
        *([("score by sector", each(lambda x: ", ".join(
            f"{k} {v['score_mean']:.2f} ({v['episodes']})" for k, v in x["per_sector"].items() if v["episodes"])))]
          if "per_sector" in s[0] else []),
        ("goal, no LOS", each(lambda x: f"{100 * x['score_fraction']:.1f}% of aircraft")),
        ("LOS / episode", each(lambda x: f"{x['los_aircraft_per_episode']:.3f} aircraft, "
                                         f"{x['los_pairs_per_episode']:.3f} pairs")),
        *([("BlueSky CD", each(lambda x: f"{x['bluesky_cd_los_aircraft_per_episode']:.3f} aircraft, "
                                         f"{x['bluesky_cd_los_pairs_per_episode']:.3f} pairs"))]
          if "bluesky_cd_los_pairs_per_episode" in s[0] else []),
        ("actions d/h/a", each(lambda x: "/".join(f"{100 * x['action_fraction'][a]:.1f}"
                                                 for a in ("decelerate", "hold", "accelerate")) + " %")),
        ("speed changes", each(lambda x: f"{x['speed_changes_per_aircraft']:.3f} per aircraft, "
                                         f"{x['speed_changes_per_episode']:.2f} per episode")),
        ("manoeuvres", each(lambda x: "not counted (resumed from an older partial evaluation)"
                            if x["speed_manoeuvres_per_aircraft"] is None
                            else f"{x['speed_manoeuvres_per_aircraft']:.3f} per aircraft (runs of one advisory)")),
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


# ----- entry points ----------------------------------------------------------------------------------------
CONFIG_MODULE = "atc_torchrl.evaluation.conf"  # eval.yaml: the schema plus Hydra's settings for this app


def _hydra_task(cfg: DictConfig):
    """The job of `-m` sweeps and Hydra's flags: the same run, overrides as Hydra parsed them."""
    from hydra.core.hydra_config import HydraConfig

    try:
        run(cfg, list(HydraConfig.get().overrides.task))
    except (ConfigError, WriteError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        sys.exit(2)


def compose_config(argv: list[str], config_name: str, module: str | None = None) -> DictConfig:
    """The config of `argv` (Hydra overrides) on `config_name`: a YAML of `module`, or a ConfigStore node."""
    from hydra import compose, initialize, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    try:
        with (initialize_config_module(module, version_base="1.3") if module
              else initialize(config_path=None, version_base="1.3")):
            return compose(config_name, overrides=argv)
    finally:
        GlobalHydra.instance().clear()


def run_command(argv: list[str], doc: str, schema, where: str, compose_fn, task, sweep=None) -> int:
    """The frame of a key=value command: --help prints `doc` and the schema's fields (declared at `where`); logs
    go to stderr; `compose_fn(argv)` composes (Hydra's errors as one line), `task(cfg, argv)` runs. Bad input
    (ConfigError, WriteError) is one `error:` line and exit 2; `sweep(argv)` takes flags (-m, --cfg, ...)."""
    from atc_torchrl.cli import compose_error
    from atc_torchrl.utils.report import setup_logging

    if any(a in ("-h", "--help", "help") for a in argv):
        sys.stderr.write(doc + f"\nFields ({where}):\n" + OmegaConf.to_yaml(OmegaConf.structured(schema)))
        return 0
    setup_logging()
    for h in log.handlers:  # log to the stderr of now (an earlier setup_logging may have bound another one)
        if type(h) is logging.StreamHandler:
            h.stream = sys.stderr  # not setStream: it flushes the old stream, which may be closed
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    if sweep is not None and any(a.startswith("-") for a in argv):
        sweep(argv)
        return 0
    try:
        cfg = compose_fn(argv)
    except Exception as exc:  # Hydra's override and composition errors, as one line
        sys.stderr.write(f"error: {compose_error(exc)}\n")
        return 2
    try:
        task(cfg, argv)
    except (ConfigError, WriteError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("interrupted: rerun the same command to go on (an evaluation of one episode at a time, "
                         "BlueSky's, resumes after its last finished episode)\n")
        return 130
    return 0


def _sweep(argv: list[str]):
    """-m sweeps, --cfg, ...: Hydra runs the jobs."""
    import hydra

    sys.argv = [sys.argv[0], *argv]
    hydra.main(config_path="pkg://" + CONFIG_MODULE, config_name="eval", version_base="1.3")(_hydra_task)()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    t0 = time.perf_counter()

    def task(cfg, overrides):
        run(cfg, overrides)
        log.info("evaluation done in %.1f s", time.perf_counter() - t0)

    return run_command(argv, __doc__, EvalConfig, "EvalConfig in atc_torchrl/evaluation/cli.py",
                       lambda a: compose_config(a, "eval", CONFIG_MODULE), task, sweep=_sweep)


if __name__ == "__main__":
    sys.exit(main())
