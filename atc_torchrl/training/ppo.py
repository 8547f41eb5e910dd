"""The PPO update: GAE per aircraft slot, advantage normalisation over valid entries, ClipPPOLoss epochs.

Only agent-steps of active aircraft are trained on: the batch [E, T, M] is compacted to its N valid entries
before the epochs, and each minibatch's intruder padding is trimmed to its largest real intruder count. The
network then does no work for empty slots or padding (most of the slots, on the paper's cases).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value.functional import generalized_advantage_estimate

from atc_torchrl.errors import TrainingDiverged
from atc_torchrl.training.kickstart import TEACHER_KEY, KickstartPPOLoss, kick_loss
from atc_torchrl.utils.hardware import use_bf16
from atc_torchrl.models.policy import (
    ACTION_KEY, INTRUDER_MASK_KEY, INTRUDERS_KEY, LOG_PROB_KEY, MASK_KEY, OBS_KEY, VALUE_KEY,
)

ADV_KEY, TARGET_KEY = ("agents", "advantage"), ("agents", "value_target")
TRAIN_KEYS = ["observation", "intruders", "intruder_mask", "mask", "action", "action_log_prob"]


def make_loss(actor, critic, algo) -> ClipPPOLoss:
    loss = KickstartPPOLoss(  # ClipPPOLoss keeping its last distribution (training/kickstart.py)
        actor,
        critic,
        clip_epsilon=algo.clip_epsilon,
        entropy_coeff=algo.entropy_coef,
        critic_coeff=algo.critic_coef,
        loss_critic_type=algo.critic_loss,  # l2: the paper's squared advantage (torchrl defaults to smooth_l1)
        normalize_advantage=False,  # torchrl's ignores the mask: normalised over valid entries below
    )
    loss.set_keys(
        advantage=ADV_KEY, value_target=TARGET_KEY, value=VALUE_KEY, action=ACTION_KEY,
        sample_log_prob=LOG_PROB_KEY, reward=("agents", "reward"), done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.loss_mask_key = MASK_KEY  # every loss term ignores empty slots (also when not compacted)
    return loss


@torch.no_grad()
def add_advantages(batch: TensorDict, body, gamma: float, lmbda: float) -> TensorDict:
    """GAE over time for every aircraft slot with that slot's own done flags. batch: [E, T].

    V(s_t) is the value the policy wrote while collecting (same weights); V(s_{t+1}) is the next step's, and
    one extra forward pass gives it for the last step. Where the slot's aircraft left (terminated) nothing is
    bootstrapped. A truncated episode (done, not terminated) bootstraps from its own final state: the next
    step of the batch is already the next episode, so those entries get their own forward pass.
    """
    value = batch.get(VALUE_KEY)  # [E, T, M, 1]
    nxt = batch.get("next")
    keys = (OBS_KEY, INTRUDERS_KEY, INTRUDER_MASK_KEY, MASK_KEY)
    last_value = body(nxt[:, -1].select(*keys).clone()).get(VALUE_KEY)
    next_value = torch.cat([value[:, 1:], last_value.unsqueeze(1)], dim=1)
    cut = nxt.get("truncated").squeeze(-1)[:, :-1]  # [E, T-1]: steps whose episode was truncated
    if cut.any():
        e, t = cut.nonzero(as_tuple=True)
        own = body(nxt[e, t].select(*keys).clone()).get(VALUE_KEY)  # V of each truncated episode's last state
        next_value[e, t] = own
    adv, target = generalized_advantage_estimate(
        gamma, lmbda, value, next_value,
        nxt.get(("agents", "reward")), nxt.get(("agents", "done")), nxt.get(("agents", "terminated")), time_dim=1,
    )
    batch.set(ADV_KEY, adv)
    batch.set(TARGET_KEY, target)
    return batch


def valid_entries(batch: TensorDict) -> TensorDict:
    """The N agent-steps of active aircraft, flat [N], with advantages normalised over exactly them. Under
    env.advisory_min_interval_s the steps whose action the env overrode (advisory_lock > 0 at the decision:
    the sampled action had no effect) are left out too; GAE ran over them (add_advantages)."""
    agents = batch.get("agents")
    mask = agents.get("mask")
    if "advisory_lock" in agents.keys():  # a lever on (envs/advisory.py); the lock is 0 without an interval
        mask = mask & (agents.get("advisory_lock") == 0)
    flat = agents.select(*TRAIN_KEYS, "advantage", "value_target")[mask]
    adv = flat.get("advantage")
    flat.set("advantage", (adv - adv.mean()) / adv.std().clamp(min=1e-6) if adv.numel() > 1 else adv * 0)
    return flat


class FiniteGuard:
    """Skips an optimiser step whose loss, gradient or resulting weights are not finite (the weights are put
    back as they were), and stops the run after `limit` such steps in a row, with one clear line."""

    def __init__(self, limit: int):
        self.limit, self.in_row, self.skipped = limit, 0, 0

    def ok(self, loss: torch.Tensor, grad_norm: torch.Tensor) -> bool:
        return bool(torch.isfinite(loss)) and bool(torch.isfinite(grad_norm))

    def bad(self, what: str, lr: float):
        self.in_row += 1
        self.skipped += 1
        if self.in_row >= self.limit:
            raise TrainingDiverged(
                f"the update diverged: {self.in_row} optimiser steps in a row had a non-finite {what} (each was "
                f"skipped); lower algo.lr (now {lr:g}) or algo.max_grad_norm"
            )

    def good(self):
        self.in_row = 0


def ppo_update(loss: ClipPPOLoss, optim, flat: TensorDict, algo, generator: torch.Generator,
               guard: FiniteGuard | None = None, kick: float = 0.0) -> dict:
    """Epochs of shuffled minibatches over the flat valid entries; returns mean losses and diagnostics.
    kick > 0 (with the teacher's actions in flat): the kickstart term, that times its cross-entropy, is added."""
    n = flat.batch_size[0]
    sums: dict[str, float] = {}
    count = 0
    guard = guard or FiniteGuard(algo.max_bad_steps)
    skipped_before = guard.skipped
    params = [p for g in optim.param_groups for p in g["params"]]
    lr = optim.param_groups[0]["lr"]
    device = flat.device or torch.device("cpu")
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16(algo.bf16, device.type))
    for _ in range(algo.epochs):
        perm = torch.randperm(n, generator=generator).to(device)  # the CPU stream, on the data's device
        for idx in perm.split(algo.minibatch_size):
            if idx.numel() < 2:
                continue
            agents = flat[idx]  # the network trims intruder padding per minibatch (ActiveSlotsNet)
            td = TensorDict(agents=agents, batch_size=[idx.numel()])
            with autocast:
                out = loss(td)
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            if kick > 0 and TEACHER_KEY in agents.keys():
                ce, agree = kick_loss(loss, agents)
                total = total + kick * ce
                out.set("loss_kickstart", ce.detach())
                out.set("teacher_agreement", agree)
            optim.zero_grad(set_to_none=True)
            if not bool(torch.isfinite(total.detach())):
                guard.bad("loss", lr)
                continue
            total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, algo.max_grad_norm)
            if not bool(torch.isfinite(grad_norm)):
                optim.zero_grad(set_to_none=True)
                guard.bad("gradient", lr)
                continue
            before = [p.detach().clone() for p in params]
            optim.step()
            if not all(bool(torch.isfinite(p).all()) for p in params):  # a finite step can still overflow
                with torch.no_grad():
                    for p, b in zip(params, before):
                        p.copy_(b)
                guard.bad("weight after the step", lr)
                continue
            guard.good()
            for key in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "clip_fraction", "kl_approx",
                        "loss_kickstart", "teacher_agreement"):
                if key in out.keys():
                    sums[key] = sums.get(key, 0.0) + float(out[key].detach().float().mean())
            sums["grad_norm"] = sums.get("grad_norm", 0.0) + float(grad_norm)
            count += 1
    out = {k: v / max(count, 1) for k, v in sums.items()}
    out["skipped_steps"] = guard.skipped - skipped_before
    return out
