"""Policy networks: D2MAV-A (attention), the paper's baselines, the scripted policies, the registry of every
policy by name (registry.py), and the torchrl actor/critic around a network."""

from .attention import D2MAVANet
from .baselines import ConstantPolicy, D2MANet, D2MAVNet, RandomPolicy, relevance_key, sort_intruders
from .policy import SharedValueCritic, make_actor_critic, make_net
from .registry import NETWORKS, SCRIPTED
from .rules import RulesPolicy

__all__ = [
    "D2MAVANet", "D2MAVNet", "D2MANet", "ConstantPolicy", "RandomPolicy", "RulesPolicy", "relevance_key", "sort_intruders",
    "NETWORKS", "SCRIPTED", "SharedValueCritic", "make_actor_critic", "make_net",
]
