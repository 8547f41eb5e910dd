"""Evaluate a trained checkpoint, or a scripted floor, on fresh episodes.

    python -m atc_torchrl.evaluate checkpoint=runs/<date>/<run>/checkpoints/best.pt
    python -m atc_torchrl.evaluate checkpoint=PATH case=C aircraft=50 episodes=200 greedy=false
    python -m atc_torchrl.evaluate policy=hold case=B            # the scripted floors need no checkpoint
    python -m atc_torchrl.evaluate checkpoint=PATH env.los_mode=instant_relevant env.compile=false
    python -m atc_torchrl.evaluate checkpoint=PATH backend=bluesky episodes=20 export_scn=episode.scn

Arguments are key=value (a leading "+" is accepted, as in Hydra's `+case=C`):
  checkpoint  a .pt file written by train.py (its config gives the network and the environment)
  policy      random | hold: a scripted floor instead of a checkpoint (give one of the two)
  case        A, B, C, D or a sector YAML path (default: the checkpoint's case; A for scripted policies)
  aircraft    aircraft per episode (default: the checkpoint's)
  episodes    finished episodes to evaluate (default 200)
  greedy      true: argmax of the logits (default); false: actions sampled from the policy
  num_envs    episodes run side by side in one batched environment (default 50, at most `episodes`)
  backend     vector | bluesky (default: the checkpoint's, else vector): BlueSky flies the episodes (one at a time, num_envs = 1) and its own
              conflict detection (3 nm zone) referees them beside the project's LOS count
  workers     processes that share the episodes (default 1); for backend=bluesky, which flies one episode
              per process, set it to the cores you have. Worker w = 1..N plays the seed stream "eval/w"
  export_scn  PATH: also play one more episode and write it as a BlueSky scenario (.scn) for BlueSky's IC
  seed        the run seed (default: the checkpoint's); episodes come from derive_seed(seed, "eval"),
              a stream training never uses
  out         result directory (default <run dir>/eval/<case>_<aircraft>[_sampled]/, or
              runs/eval/<policy>/<case>_<aircraft>/ for scripted policies)
  threads     torch threads (default 1: evaluation batches are small, and extra OpenMP threads on a
              shared, loaded machine slow every small op down several-fold)
  device      torch device for the environment and network (default cpu)
  progress    true | false: a progress bar on stderr (default true)
  env.FIELD   any environment field (atc_torchrl/envs/config.py), e.g. env.compile=false

Prints a short table on stderr and the result JSON as the last stdout line (also <out>/result.json); the
per-episode statistics go to <out>/episodes.csv. A bad argument or an unreadable checkpoint prints one
`error: ...` line and exits with code 2.
"""

from __future__ import annotations

import csv
import logging
import sys
import time
from pathlib import Path

import torch
import yaml

from atc_torchrl.errors import ConfigError

log = logging.getLogger("atc_torchrl")

ROOT = Path(__file__).resolve().parents[2]
SCRIPTED = ("random", "hold")
RAW = {"checkpoint", "out", "case", "backend", "policy", "device", "export_scn"}  # taken as strings, never YAML-parsed
DEFAULTS = {
    "checkpoint": None, "policy": None, "case": None, "aircraft": None, "episodes": 200, "greedy": True,
    "num_envs": 50, "backend": None, "seed": None, "out": None, "threads": None, "device": "cpu",
    "progress": True, "export_scn": None, "workers": 1,
}
ACTOR_PREFIX = "actor_network_params."  # ClipPPOLoss's state dict: the actor's weights under this prefix


# ----- arguments -------------------------------------------------------------------------------------------
def parse_args(argv: list[str]) -> tuple[dict, dict]:
    """key=value arguments -> (options, env overrides). Every problem is a ConfigError naming the argument."""
    opts, env = dict(DEFAULTS), {}
    for arg in argv:
        key, sep, value = arg.lstrip("+").partition("=")
        if not sep or not key:
            raise ConfigError(f"argument {arg!r}: expected key=value (e.g. checkpoint=runs/.../best.pt); see --help")
        if key.startswith("env."):
            env[key[4:]] = _yaml_value(key, value)
            continue
        if key not in DEFAULTS:
            raise ConfigError(f"unknown argument {key!r}; allowed: {sorted(DEFAULTS)} and env.FIELD=value")
        opts[key] = value if key in RAW else _yaml_value(key, value)
        if opts[key] in ("", "null", "None"):
            opts[key] = None
    for key in ("aircraft", "episodes", "num_envs", "threads", "workers"):
        v = opts[key]
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ConfigError(f"{key} = {v!r}: must be a positive integer")
    if opts["seed"] is not None and (isinstance(opts["seed"], bool) or not isinstance(opts["seed"], int)):
        raise ConfigError(f"seed = {opts['seed']!r}: must be an integer")
    for key in ("greedy", "progress"):
        if not isinstance(opts[key], bool):
            raise ConfigError(f"{key} = {opts[key]!r}: must be true or false")
    if (opts["checkpoint"] is None) == (opts["policy"] is None):
        raise ConfigError("give either checkpoint=PATH (a trained policy) or policy=random|hold (a scripted floor)")
    if opts["policy"] is not None and opts["policy"] not in SCRIPTED:
        raise ConfigError(f"policy = {opts['policy']!r}: choose one of {list(SCRIPTED)} (or give checkpoint=PATH)")
    return opts, env


def _yaml_value(key: str, value: str):
    try:
        return yaml.safe_load(value) if value != "" else None
    except yaml.YAMLError:
        raise ConfigError(f"{key} = {value!r}: not a valid value") from None


# ----- policies ----------------------------------------------------------------------------------------------
def policy_from_payload(payload: dict, path, greedy: bool = True, seed: int | None = None, device="cpu"):
    """Rebuild the network of a checkpoint from its config and load the actor's weights -> (LogitsPolicy, cfg)."""
    from atc_torchrl.evaluation.rollout import LogitsPolicy
    from atc_torchrl.models import make_net
    from atc_torchrl.training.checkpoint import load_model_weights

    cfg = checkpoint_config(payload, path)
    model = dict(cfg.get("model") or {})
    name = model.pop("name", None)
    if name is None:
        raise ConfigError(f"checkpoint {path}: its config has no model.name")
    try:
        net = make_net(name, **model)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"checkpoint {path}: cannot rebuild its model {name!r} ({exc})") from None
    state = payload.get("loss")
    if not isinstance(state, dict):
        raise ConfigError(f"checkpoint {path}: holds no network weights (no 'loss' state)")
    load_model_weights(net, actor_weights(state, net, path), path)
    net.eval().to(device)
    return LogitsPolicy(net, greedy=greedy, seed=seed), cfg


def actor_weights(state: dict, net: torch.nn.Module, path) -> dict:
    """The bare network's weights out of a ClipPPOLoss state dict.

    The actor's parameters sit under "actor_network_params." followed by the path of the network inside the
    actor (e.g. "module.0.module." for ProbabilisticActor -> TensorDictModule -> net, with one more level
    where the net is wrapped); that inner prefix is found from the network's own last parameter name, so
    any wrapping of the network inside the actor loads the same way."""
    actor = {k[len(ACTOR_PREFIX):]: v for k, v in state.items() if k.startswith(ACTOR_PREFIX)}
    if not actor:
        raise ConfigError(f"checkpoint {path}: its 'loss' state holds no actor weights ({ACTOR_PREFIX}*)")
    probe = next(reversed(net.state_dict()))  # e.g. "W2.weight"
    hits = sorted((k for k in actor if k == probe or k.endswith("." + probe)), key=len)
    if not hits:
        raise ConfigError(
            f"checkpoint {path}: its network does not match its model config (no {probe!r} among the actor's "
            "weights); it was written by another version of atc-torchrl"
        )
    prefix = hits[0][: len(hits[0]) - len(probe)]
    return {k[len(prefix):]: v for k, v in actor.items() if k.startswith(prefix)}


def checkpoint_config(payload: dict, path) -> dict:
    try:
        cfg = yaml.safe_load(payload.get("config", ""))
    except yaml.YAMLError:
        cfg = None
    if not isinstance(cfg, dict) or not isinstance(cfg.get("env"), dict):
        raise ConfigError(f"checkpoint {path}: its config (YAML text) is missing or unreadable")
    return cfg


def scripted_policy(name: str, seed: int):
    from atc_torchrl.evaluation.rollout import ConstantPolicy
    from atc_torchrl.models import RandomPolicy

    return RandomPolicy(seed=seed) if name == "random" else ConstantPolicy(1)


def default_env_cfg() -> dict:
    """The training default (conf/env/default.yaml), or EnvConfig's defaults where conf/ is not shipped."""
    path = ROOT / "conf" / "env" / "default.yaml"
    if path.is_file():
        return yaml.safe_load(path.read_text())
    from dataclasses import asdict

    from atc_torchrl.envs import EnvConfig

    return asdict(EnvConfig())


def default_out(opts: dict, case: str, aircraft: int) -> Path:
    tag = f"{Path(str(case)).stem}_{aircraft}"
    if opts["policy"] is not None:
        return Path("runs") / "eval" / opts["policy"] / tag
    ck = Path(opts["checkpoint"]).resolve()
    run_dir = ck.parent.parent if ck.parent.name == "checkpoints" else ck.parent
    return run_dir / "eval" / (tag if opts["greedy"] else tag + "_sampled")


# ----- the evaluation ----------------------------------------------------------------------------------------
def _play_shard(policy, cfg: dict, episodes: int, num_envs: int, seed: int, shard: int, device, progress):
    """One process's share of an evaluation: shard 0 is the single-process evaluation's episode stream."""
    from atc_torchrl import make_env
    from atc_torchrl.evaluation.rollout import play
    from atc_torchrl.utils.seeding import derive_seed

    if shard:  # worker processes: torch threads as the parent's, own action-sampling streams
        torch.set_num_threads(1)
        for m in policy.modules():
            if isinstance(getattr(m, "generator", None), torch.Generator):
                m.generator.manual_seed(derive_seed(seed, f"eval/actions/{shard}"))
    env_seed = derive_seed(seed, "eval" if shard == 0 else f"eval/{shard}")
    env = make_env(num_envs=num_envs, seed=env_seed, device=device, **cfg)
    desc, position = ("eval", None) if shard == 0 else (f"eval worker {shard}", shard - 1)  # a bar each
    return play(env, policy, episodes, progress=progress, desc=desc, position=position), env_seed


def _play_sharded(policy, cfg, episodes, num_envs, seed, workers, device, progress):
    """`workers` spawned processes (BlueSky is one simulator per process), the episodes split evenly."""
    import concurrent.futures as cf
    import multiprocessing as mp

    sizes = [episodes // workers + (w < episodes % workers) for w in range(workers)]
    t0 = time.perf_counter()
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_play_shard, policy, cfg, n, num_envs, seed, w + 1, device, progress)
                   for w, n in enumerate(sizes) if n]
        parts = []
        for f in futures:
            parts.append(f.result()[0])
            log.info("evaluation worker %d/%d done", len(parts), len(futures))
    raw = {k: sum((p[k] for p in parts), []) for k, v in parts[0].items() if isinstance(v, list) and k != "actions"}
    raw["actions"] = [sum(p["actions"][i] for p in parts) for i in range(3)]
    raw["agent_steps"] = sum(p["agent_steps"] for p in parts)
    raw["wall_s"] = time.perf_counter() - t0
    return raw


def evaluate_policy(policy, env_cfg: dict, episodes: int, num_envs: int, seed: int,
                    device="cpu", progress: bool = True, workers: int = 1) -> tuple[dict, dict]:
    """Play `episodes` fresh episodes (env seed derive_seed(seed, "eval")) -> (summary, raw play() result).

    Usable from training code too: pass any torchrl policy and the env config as a plain dict. workers > 1
    spreads the episodes over that many processes (their seed streams "eval/1", "eval/2", ...)."""
    from atc_torchrl.evaluation.rollout import summarize
    from atc_torchrl.training.loop import resolve_env_cfg

    backend = env_cfg.get("backend", "vector")
    num_envs = 1 if backend == "bluesky" else min(num_envs, episodes)  # BlueSky: one episode per process
    cfg = resolve_env_cfg(env_cfg, num_envs)
    if workers > 1:
        raw, env_seed = _play_sharded(policy, cfg, episodes, num_envs, seed, workers, device, progress), None
    else:
        raw, env_seed = _play_shard(policy, cfg, episodes, num_envs, seed, 0, device, progress)
    summary = summarize(raw)
    n = max(len(raw["score"]), 1)
    aircraft = sum(raw["aircraft"]) or 1
    summary.update(
        score_fraction=round(sum(raw["score"]) / aircraft, 4),
        speed_changes_per_aircraft=round(sum(raw["speed_changes"]) / aircraft, 4),
        speed_changes_per_episode=round(sum(raw["speed_changes"]) / n, 4),
        intruder_overflow_per_episode=round(sum(raw["intruder_overflow"]) / n, 4),
        episode_steps_mean=round(sum(raw["steps"]) / n, 2),
        action_counts={"decelerate": raw["actions"][0], "hold": raw["actions"][1], "accelerate": raw["actions"][2]},
        agent_steps=raw["agent_steps"],
        agent_steps_per_s=round(raw["agent_steps"] / max(raw["wall_s"], 1e-9)),
        wall_s=round(raw["wall_s"], 2),
        eval_seed=env_seed,
        num_envs=num_envs,
        workers=workers,
        compile=bool(cfg.get("compile", False)),
        backend=backend,
    )
    if "bluesky_los_pairs" in raw:  # BlueSky's own conflict detection, 1 s checks with a los_nm zone
        summary.update(
            bluesky_cd_los_pairs_per_episode=round(sum(raw["bluesky_los_pairs"]) / n, 4),
            bluesky_cd_los_aircraft_per_episode=round(sum(raw["bluesky_los_aircraft"]) / n, 4),
        )
    return summary, raw


def evaluate(argv: list[str]) -> dict:
    """The whole command: parse, build, play, report. Returns the result dict (already emitted)."""
    from atc_torchrl.envs import EnvConfig
    from atc_torchrl.training.checkpoint import load_checkpoint
    from atc_torchrl.training.loop import resolve_env_cfg
    from atc_torchrl.utils.report import emit_result
    from atc_torchrl.utils.seeding import derive_seed

    opts, env_over = parse_args(argv)
    if opts["checkpoint"] is not None:
        payload = load_checkpoint(opts["checkpoint"])
        cfg = checkpoint_config(payload, opts["checkpoint"])
        seed = opts["seed"] if opts["seed"] is not None else int(cfg.get("seed", 0))
        policy, cfg = policy_from_payload(payload, opts["checkpoint"], opts["greedy"],
                                          derive_seed(seed, "eval/actions"), opts["device"])
        env_cfg = dict(cfg["env"])
        counters = payload.get("counters", {}) or {}
        what = {"policy": "checkpoint", "checkpoint": str(opts["checkpoint"]), "model": cfg["model"]["name"],
                "trained_iterations": int(counters.get("iteration", 0)),
                "trained_agent_steps": int(counters.get("agent_steps", 0))}
    else:
        seed = opts["seed"] if opts["seed"] is not None else 0
        policy = scripted_policy(opts["policy"], derive_seed(seed, "eval/actions"))
        env_cfg = default_env_cfg()
        what = {"policy": opts["policy"], "checkpoint": None, "model": None}
    torch.set_num_threads(opts["threads"] or 1)
    for key, value in env_over.items():  # env.FIELD=value; a nested field takes a mapping, e.g. env.reward={...}
        env_cfg[key] = value
    if opts["case"] is not None:
        env_cfg["case"] = opts["case"]
    if opts["aircraft"] is not None:
        env_cfg["aircraft"] = opts["aircraft"]
    if opts["backend"] is not None:
        env_cfg["backend"] = opts["backend"]
    EnvConfig.from_dict(resolve_env_cfg(env_cfg, opts["num_envs"]))  # a bad env.FIELD fails before any work
    out = Path(opts["out"]) if opts["out"] else default_out(opts, env_cfg["case"], env_cfg["aircraft"])

    greedy = opts["greedy"] if what["policy"] == "checkpoint" else None
    log.info("evaluating %s on case %s, %d aircraft, %d episodes (%s), seed %d",
             what["checkpoint"] or f"the {what['policy']} policy", env_cfg["case"], env_cfg["aircraft"],
             opts["episodes"], {True: "greedy", False: "sampled", None: "scripted"}[greedy], seed)
    summary, raw = evaluate_policy(policy, env_cfg, opts["episodes"], opts["num_envs"], seed,
                                   device=opts["device"], progress=opts["progress"], workers=opts["workers"])
    out.mkdir(parents=True, exist_ok=True)
    write_episodes(out / "episodes.csv", raw, summary["episodes"])
    result = {**what, "case": env_cfg["case"], "aircraft": env_cfg["aircraft"], "greedy": greedy,
              "seed": seed, **summary, "out": str(out)}
    if opts["export_scn"]:
        result["scenario"] = export_scenario(policy, env_cfg, opts, seed, what)
    print_table(result)
    return emit_result(result, out)


def export_scenario(policy, env_cfg: dict, opts: dict, seed: int, what: dict) -> dict:
    """One more episode (its own seed stream) written as a BlueSky scenario -> path and its statistics."""
    from atc_torchrl import make_env
    from atc_torchrl.evaluation.scenario_export import export_episode
    from atc_torchrl.training.loop import resolve_env_cfg
    from atc_torchrl.utils.seeding import derive_seed

    env_seed = derive_seed(seed, "eval/scenario")
    env = make_env(seed=env_seed, device=opts["device"], **resolve_env_cfg(env_cfg, 1))
    desc = (f"policy {what['checkpoint'] or what['policy']}, case {env_cfg['case']}, {env_cfg['aircraft']} "
            f"aircraft, {env.cfg.backend} backend, {env.cfg.performance} performance, env seed {env_seed}")
    path, stats = export_episode(env, policy, opts["export_scn"], desc)
    log.info("scenario written to %s (score %d, %d LOS pairs)", path, stats["score"], stats["los_pairs"])
    return {"path": path, "env_seed": env_seed, **stats}


def write_episodes(path: Path, raw: dict, n: int):
    keys = [k for k in raw if isinstance(raw[k], list) and len(raw[k]) == n and k != "actions"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", *keys])
        for i in range(n):
            w.writerow([i, *(raw[k][i] for k in keys)])


def print_table(r: dict):
    af = r["action_fraction"]
    rows = [
        ("policy", r["checkpoint"] or r["policy"]),
        ("setting", f"case {r['case']}, {r['aircraft']} aircraft, {r['episodes']} episodes, "
                    f"{ {True: 'greedy', False: 'sampled', None: 'scripted'}[r['greedy']] }, seed {r['seed']}, "
                    f"{r['backend']} backend"),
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


def main(argv: list[str] | None = None) -> int:
    from atc_torchrl.utils.report import setup_logging

    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        sys.stderr.write(__doc__)
        return 0
    setup_logging()
    for h in log.handlers:  # log to the stderr of now (an earlier setup_logging may have bound another one)
        if type(h) is logging.StreamHandler:
            h.stream = sys.stderr  # not setStream: it flushes the old stream, which may be closed
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    t0 = time.perf_counter()
    try:
        evaluate(argv)
    except ConfigError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        return 130
    log.info("evaluation done in %.1f s", time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
