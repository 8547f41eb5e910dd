"""The evaluate command's schema (`EvalConfig`, registered as the ConfigStore node `base_eval` that
conf/commands/evaluate.yaml builds on) and its checks."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from hydra.core.config_store import ConfigStore

from atc_torchrl.commands.policy_source import check_policy_source
from atc_torchrl.config import check_device
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError
from atc_torchrl.evaluation.evaluate import MODES

MODE_CHOICES = ("both", *MODES)


@dataclass
class EvalConfig:
    checkpoint: Optional[str] = None  # a .pt file written by train.py (its config gives network and env)
    policy: Optional[str] = None  # a scripted policy of models/registry.py (random, hold, rules, mvp) instead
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
        check_policy_source(self, ("episodes", "num_envs", "workers", "threads"))
        _check_not_a_train_preset(self.case)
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


def _check_not_a_train_preset(case: Optional[str]):
    """train.py's +case=NAME presets that are more than a sector (conf/case/generalist.yaml: sectors, traffic and
    features) are not evaluate's case=; one error spells out the evaluate arguments that play the same."""
    from atc_torchrl.airspace.catalog import case_names
    from atc_torchrl.commands.app import CONF

    preset = CONF / "case" / f"{case}.yaml"
    if case is None or case in case_names() or not preset.is_file():
        return
    import yaml

    env = (yaml.safe_load(preset.read_text()) or {}).get("env", {})
    args = " ".join(f"env.{k}={v}".replace(" ", "") if k != "case" else f"case={v}" for k, v in env.items())
    raise ConfigError(f"case={case} is a train.py preset (conf/case/{case}.yaml), not a sector: evaluate its "
                      f"episodes with {args} (a checkpoint brings its own env.features)")


ConfigStore.instance().store(name="base_eval", node=EvalConfig)
