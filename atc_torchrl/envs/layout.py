"""The environment's TensorDict layout: its keys, specs, traffic state and output (docs/reference/contracts.md)."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded

from atc_torchrl.envs import features as F
from atc_torchrl.sim.base import HOLD

STAT_KEYS = ("score", "los_aircraft", "los_pairs", "speed_changes", "aircraft", "intruder_overflow", "steps",
             "sector", "departed", "delay_ds", "tas_change_dkt")
# sector: the episode's sector, an index into the case's (case D: 0 A, 1 B, 2 C). The controller's metrics
# (docs/evaluation.md), whole units of 0.1 so that every stat stays int64: departed = aircraft that left
# (goal or removed); delay_ds = the sum over them of (time flown - distance flown at the entry speed), each
# rounded to 0.1 s; tas_change_dkt = the sum of |TAS change| of every aircraft-step, in 0.1 kt (a work proxy).
STATE_KEYS = ("sector", "t", "route", "arrival", "s", "v", "acc", "pos", "entered", "left", "los", "success",
              "los_pairs", "speed_changes", "intruder_overflow", "delay_ds", "tas_change", "prev_action",
              "advisory_lock", "target_v")
METRIC_STATE = ("delay_ds", "tas_change")  # accumulators a state saved before them lacks (zero on load)
# The advisory levers' state (envs/advisory.py; untouched with the levers off), observed as ("agents", key)
# when one is on. A state saved before them starts from their empty values.
ADVISORY_STATE = ("prev_action", "advisory_lock", "target_v")
OBS_KEYS = ("observation", "intruders", "intruder_mask", "mask", "position")  # under "agents", with done, terminated
_new_td = TensorDict._new_unsafe  # the env's own fresh tensors, of the spec's shapes: no per-key validation


def make_specs(e: int, m: int, k: int, dev, sim_stat_keys=(), features: str = "paper", advisory: bool = False) -> dict:
    """The observation, action, reward and done specs of E episodes of M slots with K intruder slots, for the
    feature set `features` (env.features: its widths, features.py; `advisory`: a lever on, 3 ownship columns more)."""
    own_width, int_width = F.widths(features, advisory)

    def flag(*shape):
        return Categorical(2, shape=torch.Size(shape), dtype=torch.bool, device=dev)

    agents = Composite(
        observation=Unbounded((e, m, own_width), device=dev),
        intruders=Unbounded((e, m, k, int_width), device=dev),
        intruder_mask=flag(e, m, k),
        mask=flag(e, m),
        position=Unbounded((e, m, 2), device=dev),
        shape=(e, m),
        device=dev,
    )
    stats = Composite(
        {key: Unbounded((e,), dtype=torch.int64, device=dev) for key in STAT_KEYS + tuple(sim_stat_keys)},
        shape=(e,), device=dev,
    )
    return dict(
        observation_spec=Composite(agents=agents, stats=stats, shape=(e,), device=dev),
        action_spec=Composite(
            agents=Composite(action=Categorical(3, shape=(e, m), device=dev), shape=(e, m), device=dev),
            shape=(e,),
            device=dev,
        ),
        reward_spec=Composite(
            agents=Composite(reward=Unbounded((e, m, 1), device=dev), shape=(e, m), device=dev), shape=(e,), device=dev
        ),
        done_spec=Composite(
            done=flag(e, 1),
            terminated=flag(e, 1),
            truncated=flag(e, 1),
            agents=Composite(done=flag(e, m, 1), terminated=flag(e, m, 1), shape=(e, m), device=dev),
            shape=(e,),
            device=dev,
        ),
    )


def empty_state(e: int, m: int, dev) -> TensorDict:
    """The whole traffic state of E episodes of M slots as one TensorDict [E], all zero: partial resets and
    checkpoints are one line each."""

    def z(dtype, *shape):
        return torch.zeros(e, *shape, dtype=dtype, device=dev)

    return TensorDict(
        sector=z(torch.long),
        t=z(torch.long),
        route=z(torch.long, m),  # global route index (SectorSet)
        arrival=z(torch.long, m),  # step at which the slot's aircraft enters
        s=z(torch.float32, m),  # distance flown along the route (nm)
        v=z(torch.float32, m),  # TAS (kt)
        acc=z(torch.float32, m),  # kt/s at the end of the last step
        pos=z(torch.float32, m, 2),  # local x, y (nm)
        entered=z(torch.bool, m),
        left=z(torch.bool, m),  # reached the goal or removed
        los=z(torch.bool, m),  # suffered a loss of separation
        success=z(torch.bool, m),  # reached the goal without LOS
        los_pairs=z(torch.float32, m, m),  # 1.0: distinct pair (i < j) came under the minimum (float: fast)
        speed_changes=z(torch.long),
        intruder_overflow=z(torch.long),
        delay_ds=z(torch.long),  # sum of the departed aircraft's delays, 0.1 s each (rounded per aircraft)
        tas_change=z(torch.float32),  # sum of |TAS change| over the active aircraft's steps (kt)
        prev_action=z(torch.long, m) + HOLD,  # the advisory flown last step (HOLD before the first)
        advisory_lock=z(torch.long, m),  # steps the advisory in force is still kept (env.advisory_min_interval_s)
        target_v=z(torch.float32, m),  # target TAS (kt) under env.advisory=clearance; 0: none yet
        batch_size=[e],
        device=dev,
    )


def output(o: dict, sim_stats: dict, bs1: torch.Size, bs2: torch.Size, dev, reward=None):
    """The observation [n] (and the step output, with the reward; else None) as TensorDicts of the specs'
    structure, from the observation graph's tensors `o` and the simulator's statistics."""
    # 0.0 / 1.0 -> bool here, outside the graph: a compiled kernel's bool output is slower than this cast
    o["intruder_mask"] = o["intruder_maskf"].to(torch.bool)

    def build(with_reward):
        agents = {k: o[k] for k in OBS_KEYS + ADVISORY_STATE if k in o}  # advisory keys: with a lever on
        agents["done"], agents["terminated"] = o["agent_done"], o["agent_term"]
        if with_reward:
            agents["reward"] = reward
        stats = {**sim_stats, **{k: o[k] for k in STAT_KEYS}}
        return _new_td(
            {"agents": _new_td(agents, batch_size=bs2, device=dev),
             "stats": _new_td(stats, batch_size=bs1, device=dev),
             "done": o["done"], "terminated": o["terminated"], "truncated": o["truncated"]},
            batch_size=bs1, device=dev,
        )

    return build(False), (build(True) if reward is not None else None)
