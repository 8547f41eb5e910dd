"""Every policy by name: the learned networks (model.name, conf/model/<name>.yaml) and the scripted policies
(policy=<name> of the evaluate and replay commands; the experiments' performance study plays each).

Every command reads this table: ModelConfig validates model.name against NETWORKS, the experiments take
their variants and display names from it, evaluate and replay build a scripted policy from its entry. A new
network is its class (models/<name>.py), one `Network` entry and conf/model/<name>.yaml; a new scripted
policy is its class and one `Scripted` entry (docs/ARCHITECTURE.md, "Where to add").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

from atc_torchrl.errors import ConfigError
from atc_torchrl.models.attention import D2MAVANet
from atc_torchrl.models.baselines import ConstantPolicy, D2MANet, D2MAVNet, RandomPolicy
from atc_torchrl.models.rules import RulesPolicy


@dataclass(frozen=True)
class Network:
    """A learned network: its class ((observation, intruders, intruder_mask) -> (logits, value)), the
    constructor arguments that make this variant, and its name in the paper's tables."""

    cls: type
    paper_name: str
    kwargs: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Scripted:
    """A scripted policy: `build(action_seed)` makes it (a TensorDictModuleBase writing ("agents", "action");
    the seed is for those that draw actions), `label` names it in figures; `simulator`: the one it needs
    (None: any); `env`: the env fields it sets (dotted path -> value); `paper_name`: its row in the paper;
    `offline`: it reads the episode's future arrivals (env.state), so it is a bound, not a controller."""

    build: Callable[[int], object]
    label: str
    simulator: Optional[str] = None
    env: dict = field(default_factory=dict)
    paper_name: Optional[str] = None
    offline: bool = False  # plans the whole episode in advance (the oracle): the benchmark's, not the paper's tables


# The experiments train the networks in this order (their default --variants).
NETWORKS = {
    "d2mav_a": Network(D2MAVANet, "D2MAV-A"),
    "d2mav": Network(D2MAVNet, "D2MAV", {"sort": "distance"}),
    "d2ma": Network(D2MANet, "D2MA", {"sort": "distance"}),
    "d2mav_time": Network(D2MAVNet, "D2MAV-Time", {"sort": "time"}),
    "d2ma_time": Network(D2MANet, "D2MA-Time", {"sort": "time"}),
}

# The evaluations and reports list them in this order.
SCRIPTED = {
    "random": Scripted(lambda seed: RandomPolicy(seed=seed), "random advisories", paper_name="Random"),
    "hold": Scripted(lambda seed: ConstantPolicy(1), "always hold"),
    "rules": Scripted(lambda seed: RulesPolicy(), "rules (models/rules.py)"),
    # always hold, with BlueSky's own conflict resolution (MVP, speed only) flying the speeds
    "mvp": Scripted(lambda seed: ConstantPolicy(1), "BlueSky's MVP, speed only", simulator="bluesky",
                    env={"bluesky.resolution": "mvp_speed"}),
    # plans every episode in advance from env.state (a MILP, atc_torchrl/oracle/): the best known score
    "oracle": Scripted(lambda seed: _oracle(), "oracle (MILP plan, offline)", simulator="vector",
                       offline=True),
}


def _oracle():
    from atc_torchrl.oracle import OraclePolicy  # scipy's milp: imported only when the oracle is played

    return OraclePolicy()


PAPER_NAME = {name: p.paper_name for name, p in {**NETWORKS, **SCRIPTED}.items() if p.paper_name}


def network(name: str) -> Network:
    if name not in NETWORKS:
        raise ConfigError(f"model.name = {name!r}: unknown; choose one of {sorted(NETWORKS)}")
    return NETWORKS[name]


def scripted(name: str) -> Scripted:
    if name not in SCRIPTED:
        raise ConfigError(f"policy = {name!r}: choose one of {list(SCRIPTED)} (or give checkpoint=PATH)")
    return SCRIPTED[name]
