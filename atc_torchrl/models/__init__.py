"""Policy networks: D2MAV-A (attention), the paper's baselines, and the torchrl actor/critic around them."""

from .attention import D2MAVANet
from .baselines import D2MANet, D2MAVNet, RandomPolicy, relevance_key, sort_intruders
from .policy import NETS, SharedValueCritic, make_actor_critic, make_net
from .rules import RulesPolicy

__all__ = [
    "D2MAVANet", "D2MAVNet", "D2MANet", "RandomPolicy", "RulesPolicy", "relevance_key", "sort_intruders",
    "NETS", "SharedValueCritic", "make_actor_critic", "make_net",
]
