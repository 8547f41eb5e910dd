"""Evaluate a trained checkpoint, or a scripted floor, on fresh episodes: a Hydra app (Hydra's override
grammar; the schema is `EvalConfig` below, the environment is the training schema `EnvConfig`).

    python -m atc_torchrl.evaluate checkpoint=runs/<date>/<run>/checkpoints/best.pt
    python -m atc_torchrl.evaluate checkpoint=PATH case=C aircraft=50 episodes=200 greedy=false
    python -m atc_torchrl.evaluate policy=hold case=B            # the scripted floors need no checkpoint
    python -m atc_torchrl.evaluate checkpoint=PATH env.los_mode=instant_relevant env.compile=false
    python -m atc_torchrl.evaluate checkpoint=PATH simulator=bluesky episodes=20 export_scn=episode.scn
    python -m atc_torchrl.evaluate -m checkpoint=a.pt,b.pt greedy=true,false     # a Hydra sweep

The environment is the checkpoint's (the default EnvConfig for scripted policies), with `case`, `aircraft`,
`simulator` and any `env.FIELD=value` given here on top. Prints a short table on stderr and the result JSON
as the last stdout line (also <out>/result.json); the per-episode statistics go to <out>/episodes.csv. A bad
argument or an unreadable checkpoint prints one `error: ...` line and exits with code 2.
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

from atc_torchrl.config import typed
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError, WriteError

log = logging.getLogger("atc_torchrl")

SCRIPTED = ("random", "hold")


@dataclass
class EvalConfig:
    checkpoint: Optional[str] = None  # a .pt file written by train.py (its config gives network and env)
    policy: Optional[str] = None  # random | hold: a scripted floor instead of a checkpoint (give one of the two)
    case: Optional[str] = None  # A, B, C, D or a sector YAML path (default: the checkpoint's; A for scripted)
    aircraft: Optional[int] = None  # aircraft per episode (default: the checkpoint's)
    simulator: Optional[str] = None  # vector | bluesky (default: the checkpoint's); BlueSky's CD referees
    episodes: int = 200  # finished episodes to evaluate
    greedy: bool = True  # true: argmax of the logits; false: actions sampled from the policy
    num_envs: int = 50  # episodes side by side in one batched environment (at most `episodes`)
    workers: int = 1  # processes sharing the episodes (BlueSky: set it to your cores); worker w plays "eval/w"
    export_scn: Optional[str] = None  # PATH: also play one more episode and write it as a BlueSky scenario
    seed: Optional[int] = None  # the run seed (default: the checkpoint's); episodes: derive_seed(seed, "eval")
    out: Optional[str] = None  # result folder (default <run dir>/eval/<case>_<aircraft>[_sampled]/)
    threads: int = 1  # torch threads (evaluation batches are small; extra threads slow a loaded machine down)
    device: str = "cpu"
    progress: bool = True  # a progress bar on stderr
    env: EnvConfig = field(default_factory=EnvConfig)  # only the fields given as env.FIELD=... apply

    def __post_init__(self):
        for name in ("episodes", "num_envs", "workers", "threads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name} = {v!r}: must be a positive integer")
        if self.aircraft is not None and self.aircraft < 1:
            raise ConfigError(f"aircraft = {self.aircraft!r}: must be a positive integer")
        if (self.checkpoint is None) == (self.policy is None):
            raise ConfigError("give either checkpoint=PATH (a trained policy) or policy=random|hold (a scripted floor)")
        if self.policy is not None and self.policy not in SCRIPTED:
            raise ConfigError(f"policy = {self.policy!r}: choose one of {list(SCRIPTED)} (or give checkpoint=PATH)")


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
    """Build the policy and environment, play, report. Returns the result dict (already emitted)."""
    from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
    from atc_torchrl.evaluation.evaluate import evaluate_policy
    from atc_torchrl.evaluation.rollout import ConstantPolicy, LogitsPolicy
    from atc_torchrl.models import RandomPolicy
    from atc_torchrl.utils.report import emit_result
    from atc_torchrl.utils.seeding import derive_seed

    opts: EvalConfig = typed(EvalConfig, cfg)
    if opts.checkpoint is not None:
        payload = load_checkpoint(opts.checkpoint)
        net, train_cfg = network_from_checkpoint(payload, opts.checkpoint)
        seed = opts.seed if opts.seed is not None else train_cfg.seed
        policy = LogitsPolicy(net.to(opts.device), greedy=opts.greedy, seed=derive_seed(seed, "eval/actions"))
        env_cfg = asdict(train_cfg.env)
        counters = payload.get("counters", {}) or {}
        what = {"policy": "checkpoint", "checkpoint": str(opts.checkpoint), "model": train_cfg.model.name,
                "trained_iterations": int(counters.get("iteration", 0)),
                "trained_agent_steps": int(counters.get("agent_steps", 0))}
    else:
        seed = opts.seed if opts.seed is not None else 0
        policy = RandomPolicy(seed=derive_seed(seed, "eval/actions")) if opts.policy == "random" else ConstantPolicy(1)
        env_cfg = asdict(EnvConfig())
        what = {"policy": opts.policy, "checkpoint": None, "model": None}
    torch.set_num_threads(opts.threads)
    for path, value in env_overrides(overrides, cfg).items():
        _set_path(env_cfg, path, value)
    for key in ("case", "aircraft", "simulator"):
        if getattr(opts, key) is not None:
            env_cfg[key] = getattr(opts, key)
    env = typed(EnvConfig, env_cfg)  # a bad combination fails here, before any work
    out = Path(opts.out) if opts.out else default_out(opts, env.case, env.aircraft)
    _make_dir(out)  # before playing: an hour of BlueSky episodes is never lost to an unwritable folder
    if opts.export_scn:
        _make_dir(Path(opts.export_scn).parent)

    greedy = opts.greedy if what["policy"] == "checkpoint" else None
    log.info("evaluating %s on case %s, %d aircraft, %d episodes (%s), seed %d",
             what["checkpoint"] or f"the {what['policy']} policy", env.case, env.aircraft,
             opts.episodes, {True: "greedy", False: "sampled", None: "scripted"}[greedy], seed)
    summary, raw = evaluate_policy(policy, env, opts.episodes, opts.num_envs, seed, device=opts.device,
                                   progress=opts.progress, workers=opts.workers)
    write_episodes(out / "episodes.csv", raw, summary["episodes"])
    result = {**what, "case": env.case, "aircraft": env.aircraft, "greedy": greedy,
              "seed": seed, **summary, "out": str(out)}
    if opts.export_scn:
        result["scenario"] = export_scenario(policy, env, opts, seed, what)
    print_table(result)
    return emit_result(result, out)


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
    return run_dir / "eval" / (tag if opts.greedy else tag + "_sampled")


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


def write_episodes(path: Path, raw: dict, n: int):
    keys = [k for k in raw if isinstance(raw[k], list) and len(raw[k]) == n and k != "actions"]
    try:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["episode", *keys])
            for i in range(n):
                w.writerow([i, *(raw[k][i] for k in keys)])
    except OSError as exc:
        raise WriteError(f"cannot write {path}: {exc.strerror or exc}") from None


def print_table(r: dict):
    af = r["action_fraction"]
    rows = [
        ("policy", r["checkpoint"] or r["policy"]),
        ("setting", f"case {r['case']}, {r['aircraft']} aircraft, {r['episodes']} episodes, "
                    f"{ {True: 'greedy', False: 'sampled', None: 'scripted'}[r['greedy']] }, seed {r['seed']}, "
                    f"{r['simulator']} simulator"),
        ("score", f"mean {r['score_mean']:.3f}  std {r['score_std']:.3f}  median {r['score_median']:g}"
                  f"  ({100 * r['score_fraction']:.1f}% of aircraft reach the goal without LOS)"),
        ("LOS / episode", f"aircraft {r['los_aircraft_per_episode']:.3f}  pairs {r['los_pairs_per_episode']:.3f}"),
        *([("BlueSky CD", f"LOS aircraft {r['bluesky_cd_los_aircraft_per_episode']:.3f}  pairs "
                          f"{r['bluesky_cd_los_pairs_per_episode']:.3f} per episode (its own detection, "
                          "1 s checks, 3 nm zone)")] if "bluesky_cd_los_pairs_per_episode" in r else []),
        ("actions", f"decelerate {100 * af['decelerate']:.1f}%  hold {100 * af['hold']:.1f}%  "
                    f"accelerate {100 * af['accelerate']:.1f}%"),
        ("speed changes", f"{r['speed_changes_per_aircraft']:.3f} per aircraft, "
                          f"{r['speed_changes_per_episode']:.2f} per episode"),
        ("run", f"{r['agent_steps']} agent-steps in {r['wall_s']:.1f} s ({r['agent_steps_per_s']} /s) -> {r['out']}"),
    ]
    width = max(len(k) for k, _ in rows)
    sys.stderr.write("\r" + "\n".join(f"  {k:<{width}}  {v}" for k, v in rows) + "\n")  # \r: after tqdm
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


def main(argv: list[str] | None = None) -> int:
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from atc_torchrl.cli import compose_error
    from atc_torchrl.utils.report import setup_logging

    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        sys.stderr.write(__doc__ + "\nFields (EvalConfig in atc_torchrl/evaluation/cli.py):\n"
                         + OmegaConf.to_yaml(OmegaConf.structured(EvalConfig)))
        return 0
    setup_logging()
    for h in log.handlers:  # log to the stderr of now (an earlier setup_logging may have bound another one)
        if type(h) is logging.StreamHandler:
            h.stream = sys.stderr  # not setStream: it flushes the old stream, which may be closed
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    if any(a.startswith("-") for a in argv):  # -m sweeps, --cfg, ...: Hydra runs the jobs
        import hydra

        sys.argv = [sys.argv[0], *argv]
        hydra.main(config_path="pkg://" + CONFIG_MODULE, config_name="eval", version_base="1.3")(_hydra_task)()
        return 0
    t0 = time.perf_counter()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(CONFIG_MODULE, version_base="1.3"):
            cfg = compose("eval", overrides=argv)
    except Exception as exc:  # Hydra's override and composition errors, as one line
        sys.stderr.write(f"error: {compose_error(exc)}\n")
        return 2
    finally:
        GlobalHydra.instance().clear()
    try:
        run(cfg, argv)
    except (ConfigError, WriteError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        return 130
    log.info("evaluation done in %.1f s", time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
