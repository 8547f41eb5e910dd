"""Kickstarting (Schmitt et al., 2018): a cross-entropy term that pulls the policy towards a teacher's action on
the states the policy itself visits (so the teacher is asked where the student goes, as in DAgger), weighted by
a coefficient annealed linearly from `algo.kickstart_coef` to `algo.kickstart_final` (0: off) over
`algo.kickstart_episodes` of this run, and kept there.

The teachers: "rules", the rule-based scheduler (models/rules.py), which reads the same observation columns
under the paper's and the relative features, so the learned controller starts from the rule's few, safe
advisories and PPO then improves on it where the rule fails (dense traffic, merges), its reward's psi keeping
the advisories few; "imitation", the network that imitation of the oracle trained at this run's start
(training/imitation.py, <run>/checkpoints/imitation.pt), its greedy action: PPO improves on the oracle's
student without forgetting it at once. The teacher's actions are computed once per batch on the flat valid
entries (training/ppo.py).
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss

from atc_torchrl.errors import ConfigError
from atc_torchrl.models.rules import RulesPolicy

TEACHER_KEY = "teacher_action"
TEACHERS = ("none", "rules", "imitation")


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
    left = max(0.0, 1.0 - episodes / algo.kickstart_episodes)
    return float(algo.kickstart_final + (algo.kickstart_coef - algo.kickstart_final) * left)


@functools.lru_cache(maxsize=2)
def _imitation_net(path: str, mtime_ns: int):
    """The teacher network of imitation.pt (mtime_ns: a rewritten file is read again), run as the policy is on
    flat entries (ActiveSlotsNet: rows grouped by intruder count, padding trimmed)."""
    from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
    from atc_torchrl.models.policy import ActiveSlotsNet

    return ActiveSlotsNet(network_from_checkpoint(load_checkpoint(path), path)[0])


@torch.no_grad()
def add_teacher_actions(flat: TensorDict, teacher: str, run_dir=None) -> TensorDict:
    """The teacher's action for every flat valid entry [N] (all of them active aircraft); run_dir: the run's
    folder, whose checkpoints/imitation.pt is the "imitation" teacher."""
    own, intr, imask = flat.get("observation"), flat.get("intruders"), flat.get("intruder_mask").bool()
    mask = torch.ones(own.shape[:-1], dtype=torch.bool, device=own.device)
    if teacher == "rules":
        flat.set(TEACHER_KEY, RulesPolicy().act(own, intr, imask, mask))
    elif teacher == "imitation":
        path = Path(run_dir) / "checkpoints" / "imitation.pt"
        if not path.is_file():
            raise ConfigError(f"algo.kickstart=imitation: {path} is missing; it is written when a run starts with "
                              "algo.imitation_episodes > 0 (keep it beside a run's last.pt to resume)")
        net = _imitation_net(str(path), path.stat().st_mtime_ns).to(own.device)
        flat.set(TEACHER_KEY, net(own, intr, imask, mask)[0].argmax(-1))
    else:
        raise ValueError(f"unknown kickstart teacher {teacher!r}")
    return flat


def kick_loss(loss: KickstartPPOLoss, agents: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    """(cross-entropy of the teacher's actions under the current policy, the greedy action's agreement with
    them) for one minibatch, from the distribution of the loss's forward just run."""
    teacher = agents.get(TEACHER_KEY)
    dist = loss.last_dist
    ce = -dist.log_prob(teacher).mean()
    agree = (dist.logits.argmax(-1) == teacher).float().mean()
    return ce, agree.detach()
