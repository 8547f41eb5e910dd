"""The oracle: an offline, centralised planner that knows every arrival of an episode in advance and plans every
aircraft's speed profile (a MILP over passage times, planner.py), checked by an offline flight (flight.py) and
flown as a policy (policy.py). docs/oracle.md says what it assumes and what it scores."""

from atc_torchrl.oracle.flight import TrackConfig
from atc_torchrl.oracle.planner import PlanConfig
from atc_torchrl.oracle.policy import OraclePolicy

__all__ = ["OraclePolicy", "PlanConfig", "TrackConfig"]
