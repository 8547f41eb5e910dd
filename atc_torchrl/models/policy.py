"""TorchRL actor and critic around one shared network, arranged so that ClipPPOLoss runs it once.

The trap: ClipPPOLoss (torchrl 0.14.1) evaluates the actor (in `_log_weight` -> `actor.get_dist`) and then
the critic (in `loss_critic`) as two separate modules, so a shared trunk would run twice. Here:

- ONE TensorDictModule (`body`) runs the net and writes both ("agents", "logits") and
  ("agents", "state_value"). The actor is a ProbabilisticActor on top of it.
- The critic (`SharedValueCritic`) holds the same body but, when ("agents", "state_value") already
  carries autograd history, returns it as it is instead of running the net again.

Why that is sound in ClipPPOLoss.forward (torchrl 0.14.1, objectives/ppo.py):
1. forward clones its input once, `tensordict.clone(False)`, and passes that same object to `_log_weight`
   (actor) and then to `loss_critic` (critic), in that order. clone(False) copies the nested structure,
   so nothing is written back into the caller's batch.
2. `actor.get_dist` runs the actor's deterministic part in place (TensorDictSequential, inplace=True),
   so the fresh, grad-carrying value lands in that clone before `loss_critic` reads it.
3. `loss_critic` detaches its input only with separate_losses=True; with the default False the critic
   loss gradient flows through the actor's pass into the shared weights.
4. functional=True (default): the loss swaps in its own TensorDictParams, which hold the very same
   Parameter objects; the critic's params are those of the actor (nn.Module deduplicates them, so an
   optimizer over loss.parameters() sees each weight once).
A value that was stored by the collector (no grad) or any call under no_grad (GAE, evaluation) makes the
critic run the net itself, so it never silently reuses a stale value: it is also a correct GAE value net.
"""

import torch
from torch import nn
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch.distributions import Categorical
from torchrl.modules import ProbabilisticActor

from .registry import network

OBS_KEY = ("agents", "observation")
INTRUDERS_KEY = ("agents", "intruders")
INTRUDER_MASK_KEY = ("agents", "intruder_mask")
MASK_KEY = ("agents", "mask")
LOGITS_KEY = ("agents", "logits")
VALUE_KEY = ("agents", "state_value")
ACTION_KEY = ("agents", "action")
LOG_PROB_KEY = ("agents", "action_log_prob")


def make_net(name="d2mav_a", **net_kwargs):
    """The network registered as `name` (models/registry.py), with its variant's arguments under `net_kwargs`."""
    from atc_torchrl.errors import ConfigError

    entry = network(name)
    try:
        return entry.cls(**{**entry.kwargs, **net_kwargs})
    except TypeError as exc:
        raise ConfigError(f"model {name}: {exc}") from None


def trim_intruders(intruders, intruder_mask):
    """Drop trailing intruder columns that hold no real intruder anywhere in the batch (padding is exact)."""
    real = intruder_mask.reshape(-1, intruder_mask.shape[-1]).any(0).nonzero()
    k = int(real.max()) + 1 if real.numel() else 1
    return intruders[..., :k, :], intruder_mask[..., :k]


# Rows at or above which the intruders are grouped by count (ActiveSlotsNet). The intruder encoder and the
# attention are memory-bound ([rows, K, 128] tensors), so their cost follows the padded width K, not the
# FLOPs: grouping pays on an update's minibatch; on one collection step's few hundred rows the extra calls
# cost more than they save, so collection runs the rows as one block.
GROUP_MIN_ROWS = 2048


def intruder_groups(count: torch.Tensor):
    """Rows grouped by intruder count rounded up to a power of two (0, 1, 2, 4, 8, ...): -> (row order,
    [(rows in group, group width)]); each group's width is its largest real count, so padding stays < 2x."""
    group = torch.where(count > 0, torch.ceil(torch.log2(count.clamp(min=1).float())).long() + 1, 0)
    order = group.argsort(stable=True)
    _, sizes = torch.unique_consecutive(group[order], return_counts=True)
    widths = torch.segment_reduce(count[order].float(), "max", lengths=sizes).long()
    return order, list(zip(sizes.tolist(), widths.tolist()))


class ActiveSlotsNet(nn.Module):
    """Runs the network only on active aircraft slots, with intruder padding trimmed.

    On case A about 2/3 of the slots are empty at any instant and most intruder columns are padding; the
    outputs for empty slots are zeros (uniform logits, value 0), which nothing downstream uses. Large
    batches (the update, GAE) are run in groups of similar intruder count, each trimmed to its own width:
    every row's result is the same as in one block (padding is exact), only the work shrinks.
    """

    def __init__(self, net: nn.Module, sync_free: bool | None = None):
        super().__init__()
        self.net = net
        # sync_free: every slot at full intruder width, nothing read on the host (the GPU path, where
        # compaction's row counts would be a device-to-host round trip per call); None: on for CUDA inputs.
        self.sync_free = sync_free

    def forward(self, observation, intruders, intruder_mask, mask):
        lead = mask.shape
        if mask.is_cuda if self.sync_free is None else self.sync_free:
            logits, value = self.net(observation.reshape(-1, observation.shape[-1]),
                                     intruders.reshape(-1, *intruders.shape[-2:]),
                                     intruder_mask.reshape(-1, intruder_mask.shape[-1]))
            keep = mask.reshape(-1, 1)  # empty slots: zeros, as below
            return (torch.where(keep, logits, 0.0).view(*lead, -1), torch.where(keep, value, 0.0).view(*lead, -1))
        idx = mask.reshape(-1).nonzero().squeeze(-1)
        obs = observation.reshape(-1, observation.shape[-1])[idx]
        intr = intruders.reshape(-1, *intruders.shape[-2:])[idx]
        imask = intruder_mask.reshape(-1, intruder_mask.shape[-1])[idx]
        if idx.numel() >= GROUP_MIN_ROWS:
            order, groups = intruder_groups(imask.sum(-1))
            outs, start = [], 0
            for size, width in groups:
                rows = order[start:start + size]
                start += size
                outs.append(self.net(obs[rows], intr[rows, :width], imask[rows, :width]))
            logits, value = torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])
            idx = idx[order]
        else:
            intr, imask = trim_intruders(intr, imask)
            logits, value = self.net(obs, intr, imask)
        n = mask.numel()
        full_logits = logits.new_zeros(n, logits.shape[-1]).index_copy(0, idx, logits)
        full_value = value.new_zeros(n, value.shape[-1]).index_copy(0, idx, value)
        return full_logits.view(*lead, -1), full_value.view(*lead, -1)


class SharedValueCritic(TensorDictModuleBase):
    """Critic for ClipPPOLoss that reuses the value the actor's pass of the same loss call wrote."""

    def __init__(self, body: TensorDictModule, value_key=VALUE_KEY):
        super().__init__()
        self.body = body
        self.value_key = value_key
        self.in_keys, self.out_keys = list(body.in_keys), [value_key]

    def forward(self, tensordict):
        value = tensordict.get(self.value_key, None)
        if value is not None and value.requires_grad and torch.is_grad_enabled():
            return tensordict  # fresh from the actor pass: the trunk already ran for this batch
        return self.body(tensordict)


def make_actor_critic(name="d2mav_a", **net_kwargs):
    """-> (actor, critic) sharing one network. actor(td) writes ("agents", "logits" / "state_value" /
    "action" / "action_log_prob"); use the critic as ClipPPOLoss's critic and as GAE's value network."""
    body = TensorDictModule(
        ActiveSlotsNet(make_net(name, **net_kwargs)),
        in_keys=[OBS_KEY, INTRUDERS_KEY, INTRUDER_MASK_KEY, MASK_KEY],
        out_keys=[LOGITS_KEY, VALUE_KEY],
    )
    actor = ProbabilisticActor(
        body,
        in_keys=[LOGITS_KEY],
        out_keys=[ACTION_KEY],
        distribution_class=Categorical,
        return_log_prob=True,
        log_prob_key=LOG_PROB_KEY,
    )
    return actor, SharedValueCritic(body)
