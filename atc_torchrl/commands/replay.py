"""Replay one episode of any policy as figures: an animated GIF (a frame per decision) and a PNG summary.

    python -m atc_torchrl replay checkpoint=policies/d2mav_a_case_B_seed1.pt case=B out=replay/ seed=0
    python -m atc_torchrl replay checkpoint=PATH aircraft=60 mode=sampled every=2 dpi=80
    python -m atc_torchrl replay policy=hold case=A aircraft=6      # the scripted policies of models/registry.py
    python -m atc_torchrl replay policy=random case=/path/to/sector.yaml env.arrival_min_s=120

The episode is the first one of the env seed derive_seed(seed, "replay") (sampled actions and the random
policy draw from derive_seed(seed, "replay/actions")), so the same arguments give the same episode; seed
defaults to the checkpoint's (0 for scripted policies). The environment is the checkpoint's (the default
EnvConfig for scripted policies) with `case`, `aircraft`, `simulator` and any `env.FIELD=value` on top, as in
`python -m atc_torchrl evaluate`. Writes <out>/<name>.gif, <out>/<name>.png and <out>/<name>.json (the
settings, the episode's statistics and its events: every loss of separation and near encounter, with step,
aircraft slots, routes and closest approach); prints that JSON as the last stdout line. A bad argument, an
unknown case, a missing checkpoint or an unwritable out folder is one `error: ...` line, exit code 2; a
failure while writing the figures exits with 1 (commands/app.py).
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from atc_torchrl.commands.app import compose_config, make_out_dir, run_command
from atc_torchrl.commands.policy_source import check_policy_source, env_config, load_source
from atc_torchrl.config import typed
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError, WriteError
from atc_torchrl.evaluation.evaluate import MODES

log = logging.getLogger("atc_torchrl")


@dataclass
class ReplayConfig:
    checkpoint: Optional[str] = None  # a .pt file written by train.py (its config gives network and env)
    policy: Optional[str] = None  # a scripted policy of models/registry.py instead of a checkpoint (one of the two)
    case: Optional[str] = None  # A, B, C, D or a sector YAML path (default: the checkpoint's; A for scripted)
    aircraft: Optional[int] = None  # aircraft in the episode (default: the checkpoint's)
    simulator: Optional[str] = None  # vector | bluesky (default: the checkpoint's)
    mode: Optional[str] = None  # greedy (default: argmax of the logits) | sampled; checkpoints only
    seed: Optional[int] = None  # the episode: derive_seed(seed, "replay") (default: the checkpoint's seed, or 0)
    out: str = "replay"  # the folder to write to
    name: Optional[str] = None  # file stem (default replay_<case>_<aircraft>_seed<seed>)
    every: int = 1  # the GIF shows every n-th decision (and always the frames of a loss of separation, the last)
    dpi: int = 100  # resolution of both figures (the GIF is 640 px wide at 100)
    fps: int = 8  # GIF frames per second
    gif: bool = True  # false: the PNG summary and the JSON only (seconds instead of a minute)
    near_nm: float = 5.0  # pairs closer than this are near encounters (orange)
    threads: int = 1  # torch threads
    device: str = "cpu"
    progress: bool = True  # a progress bar on stderr while the GIF renders
    env: EnvConfig = field(default_factory=EnvConfig)  # only the fields given as env.FIELD=... apply

    def __post_init__(self):
        check_policy_source(self, ("every", "dpi", "fps", "threads"))
        if not self.near_nm > 0:
            raise ConfigError(f"near_nm = {self.near_nm!r}: must be a positive distance in nm (e.g. 5)")
        if self.policy is not None and self.mode is not None:
            raise ConfigError(f"mode={self.mode}: the scripted policy {self.policy} has one mode only; leave it out")
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"mode = {self.mode!r}: choose one of {list(MODES)}")
        if self.name is not None and (not self.name.strip() or "/" in self.name):
            raise ConfigError(f"name = {self.name!r}: a file stem without '/' (the folder is out=)")


ConfigStore.instance().store(name="base_replay", node=ReplayConfig)


def policy_and_env(opts: ReplayConfig, cfg: DictConfig, overrides: list[str]):
    """-> (policy, EnvConfig, seed, a label for the figures), the checkpoint's env with the overrides on top."""
    from atc_torchrl.evaluation.evaluate import mode_policy

    source = load_source(opts)
    if source.net is not None:
        mode = opts.mode or "greedy"
        policy = mode_policy(source.net, mode, source.seed, stream="replay")  # sampled: "replay/actions"
        label = f"{Path(opts.checkpoint).name} ({source.train_cfg.model.name}, {mode})"
    else:
        policy, label = source.scripted_policy("replay"), source.scripted.label
    return policy, env_config(source, opts, cfg, overrides), source.seed, label


def run(cfg: DictConfig, overrides: list[str]) -> dict:
    """Record the episode, draw it, write the files -> the result dict (also printed as JSON)."""
    from atc_torchrl import make_env
    from atc_torchrl.evaluation.recording import events, record
    from atc_torchrl.evaluation.recording_figures import write_gif, write_summary
    from atc_torchrl.utils.report import emit_result
    from atc_torchrl.utils.seeding import derive_seed

    opts: ReplayConfig = typed(ReplayConfig, cfg)
    torch.set_num_threads(opts.threads)
    policy, env_cfg, seed, label = policy_and_env(opts, cfg, overrides)
    env_seed = derive_seed(seed, "replay")
    env = make_env(num_envs=1, seed=env_seed, device=opts.device, **asdict(env_cfg))  # an unknown case fails here
    out = Path(opts.out)
    make_out_dir(out)  # before the episode and the drawing: nothing is lost to an unwritable folder
    case = Path(str(env_cfg.case)).stem
    name = opts.name or f"replay_{case}_{env_cfg.aircraft}_seed{seed}"
    log.info("recording one episode: %s, case %s, %d aircraft, seed %d (env seed %d)", label, env_cfg.case,
             env_cfg.aircraft, seed, env_seed)
    ep = record(env, policy)
    ev = events(ep, opts.near_nm)
    where = case if ep.sector.name == case else f"{case} (sector {ep.sector.name})"  # case D draws one
    title = f"{label}, case {where}, {env_cfg.aircraft} aircraft, seed {seed}"
    paths = {"png": out / f"{name}.png", "json": out / f"{name}.json"}
    if opts.gif:
        paths["gif"] = out / f"{name}.gif"
    result = {"policy": opts.checkpoint or opts.policy, "mode": None if opts.policy else opts.mode or "greedy",
              "case": env_cfg.case, "aircraft": env_cfg.aircraft, "seed": seed, "env_seed": env_seed,
              "sector": ep.sector.name, "steps": ep.steps, "stats": ep.stats, "events": ev,
              "files": {k: str(v) for k, v in paths.items()}}
    try:
        write_summary(ep, paths["png"], title, ev, dpi=opts.dpi)
        if opts.gif:
            result["gif_frames"] = write_gif(ep, paths["gif"], title, opts.near_nm, opts.every, opts.dpi, opts.fps,
                                             opts.progress)
        paths["json"].write_text(json.dumps(result, indent=2) + "\n")
    except OSError as exc:
        raise WriteError(f"cannot write to {out}: {exc.strerror or exc}; give out=<a writable folder>") from None
    log.info("score %d/%d, %d LOS pairs, %d near encounters (< %g nm): %s", ep.stats["score"], ep.stats["aircraft"],
             ep.stats["los_pairs"], len(ev["near"]), opts.near_nm, ", ".join(str(p) for p in paths.values()))
    return emit_result(result, None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    return run_command(argv, __doc__, ReplayConfig, "ReplayConfig in atc_torchrl/commands/replay.py",
                       lambda a: compose_config(a, "base_replay"), run)


if __name__ == "__main__":
    sys.exit(main())
