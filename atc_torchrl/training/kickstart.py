"""Kickstarting (Schmitt et al., 2018): a cross-entropy term that pulls the policy towards a teacher's action on
the states the policy itself visits (so the teacher is asked where the student goes, as in DAgger), weighted by
a coefficient annealed linearly from `algo.kickstart_coef` to 0 over `algo.kickstart_episodes` of this run.

The teacher is the rule-based scheduler (models/rules.py): it reads the same observation columns under the
paper's and the relative features, so the learned controller starts from the rule's few, safe advisories and
PPO then improves on it where the rule fails (dense traffic, merges), its reward's psi keeping the advisories
few. The teacher's actions are computed once per batch on the flat valid entries (training/ppo.py).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss

from atc_torchrl.models.rules import RulesPolicy

TEACHER_KEY = "teacher_action"
TEACHERS = ("none", "rules")


class KickstartPPOLoss(ClipPPOLoss):
    """ClipPPOLoss that keeps the current policy's distribution of its last forward (`last_dist`), so the
    kickstart term costs no second forward pass of the network."""

    last_dist = None

    def _log_weight(self, tensordict, adv_shape):
        out = super()._log_weight(tensordict, adv_shape)
        self.last_dist = out[1]
        return out


def kick_coef(algo, episodes: int) -> float:
    """The kickstart term's weight after `episodes` episodes of this run (0 without a teacher)."""
    if algo.kickstart == "none" or algo.kickstart_coef == 0:
        return 0.0
    return float(algo.kickstart_coef * max(0.0, 1.0 - episodes / algo.kickstart_episodes))


@torch.no_grad()
def add_teacher_actions(flat: TensorDict, teacher: str) -> TensorDict:
    """The teacher's action for every flat valid entry [N] (all of them active aircraft)."""
    if teacher != "rules":
        raise ValueError(f"unknown kickstart teacher {teacher!r}")
    own, intr, imask = flat.get("observation"), flat.get("intruders"), flat.get("intruder_mask").bool()
    mask = torch.ones(own.shape[:-1], dtype=torch.bool, device=own.device)
    flat.set(TEACHER_KEY, RulesPolicy().act(own, intr, imask, mask))
    return flat


def kick_loss(loss: KickstartPPOLoss, agents: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    """(cross-entropy of the teacher's actions under the current policy, the greedy action's agreement with
    them) for one minibatch, from the distribution of the loss's forward just run."""
    teacher = agents.get(TEACHER_KEY)
    dist = loss.last_dist
    ce = -dist.log_prob(teacher).mean()
    agree = (dist.logits.argmax(-1) == teacher).float().mean()
    return ce, agree.detach()
