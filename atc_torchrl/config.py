"""Typed configuration: one dataclass per Hydra group, the one place where each default lives.

conf/*.yaml (train.py's Hydra app) composes these schemas, registered with Hydra's ConfigStore as
`base_config`, `env/base_env`, `model/base_model`, `algo/base_algo`, `collector/base_collector` and
`logger/base_logger`; its YAML files hold only what a choice changes (a model's name, a case's sector).
Every value is checked once, when the config is turned into these objects (`to_train_config`): a bad value
is one ConfigError naming the field, before any work starts.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field
from typing import Any, Optional

import torch

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError


def _positive(prefix: str, name: str, v, integer: bool = False, zero: bool = False, allow_none: bool = False):
    if v is None and allow_none:
        return
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    ok = ok and not isinstance(v, bool) and math.isfinite(v) and (v >= 0 if zero else v > 0)
    if not ok:
        kind = "integer" if integer else "number"
        raise ConfigError(f"{prefix}.{name} = {v!r}: must be a {'non-negative' if zero else 'positive'} {kind}"
                          + (" or null" if allow_none else ""))


@dataclass
class ModelConfig:
    """The policy network (atc_torchrl/models). A field a model does not take is unused by it."""

    name: str = "d2mav_a"  # a network of models/registry.py: d2mav_a (attention), d2mav / d2mav_time (LSTM), ...
    enc_dim: int = 128  # ownship / intruder encoder width (the paper's)
    hidden_dim: int = 256  # trunk width (the paper's)
    attn_dim: Optional[int] = None  # d2mav_a: attention output width; null = enc_dim
    lstm_dim: int = 128  # d2mav: LSTM width
    n_closest: int = 5  # d2ma: intruders seen (the N closest)

    def __post_init__(self):
        from atc_torchrl.models.registry import network

        network(self.name)  # an unknown name is one ConfigError listing the registered ones
        for name in ("enc_dim", "hidden_dim", "lstm_dim", "n_closest"):
            _positive("model", name, getattr(self, name), integer=True)
        _positive("model", "attn_dim", self.attn_dim, integer=True, allow_none=True)

    def net_kwargs(self, features: Optional[str] = None, advisory: Optional[bool] = None) -> dict:
        """The constructor arguments of this model's network (the fields its class takes), with the input widths
        of the observation `features` (env.features) with or without the advisory columns (`advisory`: an
        advisory lever on); None: the run's, which TrainConfig binds here."""
        import inspect

        from atc_torchrl.envs.features import widths
        from atc_torchrl.models.registry import network

        params = inspect.signature(network(self.name).cls.__init__).parameters
        kwargs = {k: v for k, v in asdict(self).items() if k in params}
        features = features or getattr(self, "_features", "paper")
        advisory = getattr(self, "_advisory", False) if advisory is None else advisory
        if features != "paper" or advisory:  # (the paper's widths are the constructors' defaults)
            own, intr = widths(features, advisory)
            kwargs.update({k: v for k, v in (("own_dim", own), ("int_dim", intr)) if k in params})
        return kwargs


@dataclass
class AlgoConfig:
    """PPO. The paper's values unless marked "ours" (the paper gives none; docs/reference/paper_results.yaml)."""

    # ours: 1e-3 with 4 epochs; the paper's 1e-4 with 2 epochs moved the policy too little per update and sat on
    # the hold-everything plateau (docs/tuning.md)
    lr: float = 1.0e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coef: float = 1.0e-4
    critic_coef: float = 0.5  # ours: 1.0 destabilised case A (docs/tuning.md)
    critic_loss: str = "l2"  # the paper's squared advantage (torchrl defaults to smooth_l1)
    epochs: int = 4  # ours (docs/tuning.md); with critic_coef 1.0, 4 epochs had collapsed on case A
    minibatch_size: int = 4096  # ours: agent-steps per minibatch
    max_grad_norm: float = 1.0  # ours
    # ours: bfloat16 autocast for the network in the update (the output layer in fp32); "auto" = where the CPU
    # multiplies bf16 in hardware (AMX / AVX512-BF16). Off by default: not shown to learn as fp32 does (RESULTS.md)
    bf16: Any = False
    max_bad_steps: int = 5  # non-finite losses or gradients in a row (each step skipped) before the run stops
    # ours: kickstarting (training/kickstart.py): "rules" adds kickstart_coef x the cross-entropy of the rule
    # scheduler's actions ("imitation": of the network imitation trained), annealed linearly to kickstart_final
    # over this run's first kickstart_episodes episodes
    kickstart: str = "none"
    kickstart_coef: float = 1.0
    kickstart_episodes: int = 2000
    kickstart_final: float = 0.0
    # ours: imitation of the oracle before PPO (training/imitation.py): imitation_episodes oracle-flown episodes,
    # then imitation_rounds - 1 DAgger rounds as many (the network flies, the oracle labels), on imitation_envs
    # envs side by side, each round followed by imitation_epochs epochs of fitting; 0 episodes = off
    imitation_episodes: int = 0
    imitation_rounds: int = 1
    imitation_epochs: int = 10
    imitation_envs: int = 16
    imitation_objective: str = "time"  # the oracle's plan (oracle/planner.py): time, or schedule (measured worse)

    def __post_init__(self):
        for name in ("lr", "clip_epsilon", "max_grad_norm"):
            _positive("algo", name, getattr(self, name))
        for name in ("entropy_coef", "critic_coef"):
            _positive("algo", name, getattr(self, name), zero=True)
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                raise ConfigError(f"algo.{name} = {v!r}: must be in [0, 1]")
        for name in ("epochs", "max_bad_steps"):
            _positive("algo", name, getattr(self, name), integer=True)
        _positive("algo", "minibatch_size", self.minibatch_size, integer=True)
        if self.minibatch_size < 2:
            raise ConfigError(f"algo.minibatch_size = {self.minibatch_size}: must be at least 2 agent-steps")
        if self.kickstart not in ("none", "rules", "imitation"):
            raise ConfigError(f"algo.kickstart = {self.kickstart!r}: choose none, rules (the rule scheduler) or "
                              "imitation (the network imitation of the oracle trained)")
        _positive("algo", "kickstart_coef", self.kickstart_coef, zero=True)
        _positive("algo", "kickstart_final", self.kickstart_final, zero=True)
        _positive("algo", "kickstart_episodes", self.kickstart_episodes, integer=True)
        _positive("algo", "imitation_episodes", self.imitation_episodes, integer=True, zero=True)
        if self.imitation_objective not in ("schedule", "time"):
            raise ConfigError(f"algo.imitation_objective = {self.imitation_objective!r}: choose schedule (the "
                              "oracle's least time off the entry-speed schedule) or time (its least flight time)")
        for name in ("imitation_rounds", "imitation_epochs", "imitation_envs"):
            _positive("algo", name, getattr(self, name), integer=True)
        if self.bf16 not in (True, False, "auto"):
            raise ConfigError(f"algo.bf16 = {self.bf16!r}: must be true, false or auto")
        if self.critic_loss not in ("l1", "l2", "smooth_l1"):
            raise ConfigError(f"algo.critic_loss = {self.critic_loss!r}: choose one of l1, l2, smooth_l1")


START_METHODS = ("auto", "fork", "spawn", "forkserver")  # collector.start_method


@dataclass
class CollectorConfig:
    """Collection: workers = 0 runs the episodes in this process; W > 0 runs W MultiSyncCollector workers
    (backend=local) or W remote collectors on Ray (backend=ray)."""

    workers: int = 0
    parallel_episodes: int = 30  # the paper's 30 parallel workers: episodes collected side by side per update
    envs_per_worker: Optional[int] = None  # null = parallel_episodes / max(workers, 1)
    steps: int = 128  # decision steps per episode stream per update (ours)
    # true: each update gets parallel_episodes whole episodes, started together and played to their end (the
    # paper's collection; `steps` is then unused); false: fixed-length batches that cut episodes (ours)
    whole_episodes: bool = False
    # local: this machine (in-process or MultiSyncCollector workers); ray: `workers` remote collectors on Ray
    backend: str = "local"
    # backend=ray: null = a local Ray started by the run; "auto" (this machine's cluster); host:port; ray://host:port
    ray_address: Optional[str] = None
    ray_num_cpus: Optional[int] = None  # the local Ray's CPUs (null = this machine's cores, at least `workers`)
    # torch threads while this process collects (the learner's `threads` in the update): collection is many
    # small ops, which more threads slow down (docs/benchmarks.md); workers > 0 collect in processes of one
    # thread each
    threads: int = 1
    # how workers > 0 start: auto = fork for the fast simulator when CUDA is not in use in this process (a
    # worker is ready at once instead of importing torch and torchrl anew),
    # spawn otherwise (BlueSky's per-process simulator state; CUDA cannot be used in a forked child)
    start_method: str = "auto"

    def __post_init__(self):
        _positive("collector", "workers", self.workers, integer=True, zero=True)
        if self.start_method not in START_METHODS:
            raise ConfigError(f"collector.start_method={self.start_method!r}: choose one of {', '.join(START_METHODS)}")
        _positive("collector", "ray_num_cpus", self.ray_num_cpus, integer=True, allow_none=True)
        _positive("collector", "threads", self.threads, integer=True)
        if self.backend not in ("local", "ray"):
            raise ConfigError(f"collector.backend={self.backend!r}: choose local or ray")
        if self.backend == "ray" and (self.workers < 1 or self.whole_episodes):
            raise ConfigError(
                f"collector.backend=ray runs collector.workers remote collectors of fixed-length batches, but "
                f"collector.workers={self.workers}, collector.whole_episodes={str(self.whole_episodes).lower()}: "
                "set collector.workers>=1 and collector.whole_episodes=false (or collector.backend=local)"
            )
        addr = self.ray_address
        if addr is not None and addr != "auto" and not re.fullmatch(r"(ray://)?[^\s:/]+:\d{1,5}", addr):
            raise ConfigError(
                f"collector.ray_address={addr!r}: use null (a local Ray), auto (the cluster on this machine), "
                "host:port or ray://host:port"
            )
        _positive("collector", "parallel_episodes", self.parallel_episodes, integer=True)
        _positive("collector", "envs_per_worker", self.envs_per_worker, integer=True, allow_none=True)
        _positive("collector", "steps", self.steps, integer=True)
        if self.whole_episodes and self.workers:
            raise ConfigError(
                f"collector.whole_episodes=true collects in this process, but collector.workers={self.workers}: "
                "set collector.workers=0 (or collector.whole_episodes=false)"
            )

    @property
    def envs_per_process(self) -> int:
        return self.envs_per_worker or max(1, math.ceil(self.parallel_episodes / max(self.workers, 1)))


@dataclass
class WandbConfig:
    enabled: bool = True
    mode: str = "offline"  # online: needs `wandb login`; falls back to offline with a message
    project: str = "atc-torchrl"
    timeout_s: float = 30.0  # online: how long to wait for W&B's server before logging offline


@dataclass
class LoggerConfig:
    csv: bool = True  # always on: csv/ of the run dir
    tensorboard: bool = False  # needs the tensorboard package
    wandb: WandbConfig = field(default_factory=WandbConfig)

    def __post_init__(self):
        if self.wandb.mode not in ("online", "offline", "disabled"):
            raise ConfigError(f"logger.wandb.mode = {self.wandb.mode!r}: choose online, offline or disabled")


@dataclass
class BudgetConfig:
    """Stop at whichever budget comes first (null = no limit)."""

    episodes: Optional[int] = 300
    iterations: Optional[int] = None
    minutes: Optional[float] = None
    # evaluation episodes at the end, played greedy and sampled (the seed stream "eval", which neither training
    # nor the selection of best.pt uses); 0 = none
    eval_episodes: int = 50

    def __post_init__(self):
        for name in ("episodes", "iterations"):
            _positive("train", name, getattr(self, name), integer=True, allow_none=True)
        _positive("train", "minutes", self.minutes, allow_none=True)
        _positive("train", "eval_episodes", self.eval_episodes, integer=True, zero=True)


@dataclass
class ConvergenceConfig:
    window: int = 150  # the paper's rolling window
    stop: bool = False  # stop training at convergence

    def __post_init__(self):
        _positive("convergence", "window", self.window, integer=True)


@dataclass
class CheckpointConfig:
    """last.pt, and best.pt: the weights that scored best on fresh episodes of the selection seed stream
    ("select": neither training nor the final evaluation plays it), ranked by the lower of their greedy and
    sampled mean scores (a policy that only works thanks to sampling noise is not recommended)."""

    every: int = 10  # iterations between checkpoints/last.pt; 0 = only at the end (best.pt on every new best)
    # training episodes between selections (the first once convergence.window episodes were played), plus one
    # on the final weights; at 500 the selections take a few percent of the training time
    select_every: int = 500
    # fresh episodes per selection, in each mode (up to 50 side by side); 0 = no selection: best.pt = the weights
    # that played the best convergence.window-episode training rolling score (the rule before selection). With
    # env.simulator=bluesky they are flown one at a time in the learner's process: keep it small there
    select_episodes: int = 50

    def __post_init__(self):
        _positive("checkpoint", "every", self.every, integer=True, zero=True)
        _positive("checkpoint", "select_every", self.select_every, integer=True)
        _positive("checkpoint", "select_episodes", self.select_episodes, integer=True, zero=True)


@dataclass
class TrainConfig:
    """The whole training run (train.py)."""

    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    train: BudgetConfig = field(default_factory=BudgetConfig)
    convergence: ConvergenceConfig = field(default_factory=ConvergenceConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    seed: int = 0
    threads: int = 2  # learner's torch threads (set explicitly: MultiSyncCollector would lower it)
    # cpu, or cuda / cuda:N: the batched simulator, the policy, GAE and the loss on that GPU, in this
    # process (collector.workers=0; raise collector.parallel_episodes for thousands of episodes side by side)
    device: str = "cpu"
    resume: Optional[str] = None  # a checkpoint (.pt) to continue: counters, optimiser, RNG streams, episodes
    init_from: Optional[str] = None  # a checkpoint whose network weights start this run (transfer study)

    def __post_init__(self):
        _positive("", "threads", self.threads, integer=True)
        from atc_torchrl.envs.advisory import enabled

        self.model._features = self.env.features  # the network's input widths follow the observation (net_kwargs)
        self.model._advisory = enabled(self.env)  # ... and its advisory columns (a lever on)
        check_device(self.device, "device")
        if self.device != "cpu":
            c = self.collector
            if c.workers or c.backend != "local":
                raise ConfigError(
                    f"device={self.device} runs the simulator on the GPU in this process, but collector.workers="
                    f"{c.workers} (backend {c.backend}): set collector.workers=0 and give the GPU many episodes "
                    "with collector.parallel_episodes (e.g. 4096), or use device=cpu")
            if self.env.simulator != "vector":
                raise ConfigError(f"device={self.device}: env.simulator={self.env.simulator} runs on the CPU; "
                                  "use device=cpu (or env.simulator=vector)")
        if self.resume and self.init_from:
            raise ConfigError("resume and init_from are both set: resume continues a run, init_from starts a new one")
        if self.algo.kickstart == "imitation" and not (self.algo.imitation_episodes or self.init_from or self.resume):
            raise ConfigError("algo.kickstart=imitation pulls towards the network the run starts from: set "
                              "algo.imitation_episodes (e.g. 200: imitation of the oracle trains it) or init_from=")
        epw = self.collector.envs_per_process
        if self.env.simulator == "bluesky" and epw != 1:
            c = self.collector
            raise ConfigError(
                f"env.simulator=bluesky flies one episode per process, but collector.workers={c.workers} with "
                f"collector.parallel_episodes={c.parallel_episodes} puts {epw} in each: set "
                f"collector.workers={c.parallel_episodes} (or collector.parallel_episodes=1 with workers=0)"
            )

    def to_dict(self) -> dict:
        return asdict(self)


def check_device(device: Any, name: str) -> str:
    """cpu, cuda or cuda:N (the form, not whether this machine has one: a GPU run's saved config must still
    load on a CPU machine; the run itself checks that the device exists: require_device)."""
    if not (isinstance(device, str) and re.fullmatch(r"cpu|cuda(:\d+)?", device)):
        raise ConfigError(f"{name} = {device!r}: use cpu, cuda or cuda:N")
    return device


def require_device(device: str) -> torch.device:
    """The torch.device of `device`, or one ConfigError when this machine has no such GPU."""
    dev = torch.device(device)
    if dev.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if (dev.index or 0) >= n:
            build = f"torch {torch.__version__}" + ("" if torch.version.cuda else ", a CPU-only build")
            raise ConfigError(f"device={device}: this machine has {n} CUDA device(s) visible to {build}; use "
                              "device=cpu, or run on a GPU machine with a CUDA build of torch")
    return dev


def to_train_config(cfg: Any) -> TrainConfig:
    """A TrainConfig from a TrainConfig, a composed DictConfig or a plain dict (e.g. a checkpoint's config).
    Unknown keys, wrong types and bad values are one ConfigError."""
    if isinstance(cfg, TrainConfig):
        return cfg
    return typed(TrainConfig, cfg)


def typed(schema, cfg: Any):
    """`cfg` (dict or DictConfig) merged onto the schema's defaults and built (validated) as the dataclass."""
    try:
        if isinstance(cfg, DictConfig):
            cfg = OmegaConf.to_container(cfg, resolve=True)
        cfg = _renamed(dict(cfg or {}))
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), cfg))
    except OmegaConfBaseException as exc:
        raise ConfigError(omegaconf_message(exc)) from None


def omegaconf_message(exc: OmegaConfBaseException) -> str:
    """OmegaConf's multi-line report as one line: the key, then what is wrong."""
    cause = exc.__cause__ if isinstance(exc.__cause__, ConfigError) else None
    if cause is not None:  # a dataclass's own validation, raised while OmegaConf built it
        return str(cause)
    msg = str(getattr(exc, "msg", None) or exc).strip().splitlines()[0]
    key = getattr(exc, "full_key", None)
    return f"{key}: {msg}" if key else msg


def _renamed(d: dict) -> dict:
    """Configs of checkpoints written before env.backend became env.simulator."""
    env = d.get("env")
    if isinstance(env, dict) and "backend" in env:
        env = dict(env)
        env.setdefault("simulator", env.pop("backend"))
        d["env"] = env
    return d


def register_configs() -> None:
    """The schemas in Hydra's ConfigStore (conf/*.yaml name them in their defaults lists)."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=TrainConfig)
    for group, node in (("env", EnvConfig), ("model", ModelConfig), ("algo", AlgoConfig),
                        ("collector", CollectorConfig), ("logger", LoggerConfig)):
        cs.store(group=group, name=f"base_{group}", node=node)


register_configs()
