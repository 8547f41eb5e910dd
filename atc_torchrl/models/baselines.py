"""The paper's baselines ("Baselines"): D2MAV (LSTM over sorted intruders), D2MA (the N closest intruders
concatenated), their time-sorted variants (sort="time") and the uniform random policy.

Both networks keep D2MAV-A's encoders, trunk and 4-node output, so the comparison isolates how the
intruders are summarised.
"""

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence

from ..envs.features import (DIST_SCALE_NM, INT_DIST, INT_INT_D_X, INT_OWN_D_X, INT_SPEED, OWN_SPEED,
                             denorm_speed)
from .common import IntruderPolicyNet, init_weights

SORTS = ("distance", "time")


def relevance_key(observation, intruders, sort="distance"):
    """Per-intruder sort key, smaller = more relevant. observation [..., 5], intruders [..., K, 7] -> [..., K].

    "distance": ownship-intruder distance. "time": |t_own - t_int|, each aircraft's time to the shared
    intersection (distance / TAS): an intruder that will have crossed long before the ownship arrives is
    less relevant than a farther one arriving at about the same time (the paper's sorting figure). For a
    same-route intruder INT_INT_D_X is 0 and INT_OWN_D_X the signed gap, so the key is the time the
    ownship needs to cover the gap.
    """
    if sort == "distance":
        return intruders[..., INT_DIST]
    if sort == "time":
        v_own = denorm_speed(observation[..., OWN_SPEED]).clamp_min(1.0).unsqueeze(-1)  # kt
        v_int = denorm_speed(intruders[..., INT_SPEED]).clamp_min(1.0)
        t_own = intruders[..., INT_OWN_D_X] * DIST_SCALE_NM / v_own  # hours
        t_int = intruders[..., INT_INT_D_X] * DIST_SCALE_NM / v_int
        return (t_own - t_int).abs()
    raise ValueError(f"sort must be one of {SORTS}, got {sort!r}")


def sort_intruders(key, mask, closest_last=False):
    """Indices [..., K] ordering the real intruders by key (most relevant first, or last with
    closest_last=True), padding always after every real intruder. Stable, so ties keep input order."""
    k = -key if closest_last else key
    return torch.argsort(k.masked_fill(~mask, float("inf")), dim=-1, stable=True)


def _gather(x, idx):
    """x [N, K, F] reordered along K by idx [N, K']."""
    return torch.gather(x, 1, idx.unsqueeze(-1).expand(-1, -1, x.shape[-1]))


def lstm_final_state(lstm: nn.LSTM, h, lengths, packed: bool = True):
    """The LSTM's state after each row's first `lengths` steps of h [N, K, F] (real entries first), zero for
    an empty row. packed: over packed sequences (padding never computed; the lengths go to the host, as
    pack_padded_sequence needs them there); otherwise over every column, read at column length - 1 (the LSTM
    is causal, so the padding after it changes nothing): no host read, the GPU path."""
    if packed:  # lengths >= 1 for packing; empty rows run one zero step, zeroed below
        seq = pack_padded_sequence(h, lengths.clamp_min(1).cpu(), batch_first=True, enforce_sorted=False)
        _, (h_n, _) = lstm(seq)  # h_n comes back in the input's row order
        last = h_n[-1]
    else:
        out, _ = lstm(h)
        at = (lengths - 1).clamp_min(0).view(-1, 1, 1).expand(-1, 1, out.shape[-1])
        last = out.gather(1, at).squeeze(1)
    return torch.where((lengths > 0).unsqueeze(-1), last, 0.0)


class D2MAVNet(IntruderPolicyNet):
    """LSTM over the intruders, least relevant first and the most relevant LAST (the last inputs shape the
    final state most); the final hidden state takes the attention vector's place. Packed sequences, so
    padding never enters the LSTM; an aircraft without intruders gets a zero summary (as D2MAV-A)."""

    def __init__(self, own_dim=5, int_dim=7, enc_dim=128, lstm_dim=128, hidden_dim=256, n_actions=3,
                 negative_slope=0.2, sort="distance"):
        if sort not in SORTS:
            raise ValueError(f"sort must be one of {SORTS}, got {sort!r}")
        super().__init__(lstm_dim, own_dim, int_dim, enc_dim, hidden_dim, n_actions, negative_slope)
        self.sort = sort
        self.lstm = nn.LSTM(enc_dim, lstm_dim, batch_first=True)
        self.apply(init_weights)

    def summarize(self, s, own, intruders, mask):
        order = sort_intruders(relevance_key(own, intruders, self.sort), mask, closest_last=True)
        h = self.int_encoder(_gather(intruders, order))  # real intruders first, padding at the end
        lengths = mask.sum(-1)
        # Packing pays where most of the width is padding (collection: one block of mixed counts); over every
        # column is faster for the update's groups of similar count, and on a GPU it reads nothing on the host.
        packed = not h.is_cuda and bool(2 * lengths.sum() < lengths.numel() * h.shape[1])
        return lstm_final_state(self.lstm, h, lengths, packed=packed)


class D2MANet(IntruderPolicyNet):
    """The n_closest most relevant intruders' encodings concatenated in order (most relevant first),
    zero-filled where an aircraft has fewer; the rest are ignored (the paper sets N = 5)."""

    def __init__(self, own_dim=5, int_dim=7, enc_dim=128, n_closest=5, hidden_dim=256, n_actions=3,
                 negative_slope=0.2, sort="distance"):
        if sort not in SORTS:
            raise ValueError(f"sort must be one of {SORTS}, got {sort!r}")
        super().__init__(n_closest * enc_dim, own_dim, int_dim, enc_dim, hidden_dim, n_actions, negative_slope)
        self.sort, self.n_closest = sort, n_closest
        self.apply(init_weights)

    def summarize(self, s, own, intruders, mask):
        n, k = self.n_closest, intruders.shape[1]
        if k < n:  # fewer slots than N: pad so that there are always N to pick
            intruders = nn.functional.pad(intruders, (0, 0, 0, n - k))
            mask = nn.functional.pad(mask, (0, n - k))
        order = sort_intruders(relevance_key(own, intruders, self.sort), mask)[:, :n]
        h = self.int_encoder(_gather(intruders, order))
        h = torch.where(torch.gather(mask, 1, order).unsqueeze(-1), h, 0.0)  # absent -> exactly zero
        return h.flatten(1)


class RandomPolicy(TensorDictModuleBase):
    """Uniform random speed advisory for every slot: a torchrl policy (TensorDictModule-compatible).

    Reads the slot mask only for its shape; writes ("agents", "action") int64 in {0, ..., n_actions-1}.
    Pass seed for a reproducible stream (a CPU torch.Generator; actions are moved to the mask's device).
    """

    def __init__(self, n_actions=3, seed=None, mask_key=("agents", "mask"), action_key=("agents", "action")):
        super().__init__()
        self.n_actions = n_actions
        self.in_keys, self.out_keys = [mask_key], [action_key]
        self.generator = None if seed is None else torch.Generator().manual_seed(seed)

    def forward(self, tensordict):
        mask = tensordict.get(self.in_keys[0])
        action = torch.randint(self.n_actions, mask.shape, generator=self.generator)
        tensordict.set(self.out_keys[0], action.to(mask.device))
        return tensordict


class ConstantPolicy(TensorDictModuleBase):
    """Every aircraft always gives the same advisory; action 1 (hold) is the always-hold floor."""

    def __init__(self, action: int = 1):
        super().__init__()
        self.action = action
        self.in_keys, self.out_keys = [("agents", "mask")], [("agents", "action")]

    def forward(self, td):
        td.set(("agents", "action"), torch.full_like(td.get(("agents", "mask")), self.action, dtype=torch.long))
        return td
