"""What every policy network here shares: the ownship and intruder encoders, the shared actor-critic trunk
and the 4-node output (3 action logits + 1 value), Keras-style initialisation, and the flattening that lets
any leading batch shape ([E], [E, T], [N], ...) through.

A subclass only decides how the variable set of intruders becomes one fixed-length vector (`summarize`):
attention (D2MAV-A), an LSTM over sorted intruders (D2MAV) or the N closest concatenated (D2MA).
"""

import torch
from torch import nn


def init_weights(module: nn.Module) -> None:
    """Keras defaults, which the authors' implementation would have used: Glorot-uniform kernels, zero biases;
    for LSTMs orthogonal recurrent kernels and a unit forget-gate bias (Keras `unit_forget_bias=True`)."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LSTM):
        h = module.hidden_size
        for name, p in module.named_parameters():
            if name.startswith("weight_ih"):
                for g in range(4):  # per gate, as Keras sees each gate's kernel (PyTorch stacks i, f, g, o)
                    nn.init.xavier_uniform_(p.data[g * h : (g + 1) * h])
            elif name.startswith("weight_hh"):
                for g in range(4):
                    nn.init.orthogonal_(p.data[g * h : (g + 1) * h])
            elif name.startswith("bias"):
                nn.init.zeros_(p)
                if name.startswith("bias_ih"):  # PyTorch has two biases; put Keras's +1 on one of them
                    p.data[h : 2 * h] = 1.0


class IntruderPolicyNet(nn.Module):
    """Encoders + shared trunk + 4-node output; `summarize` (subclass) encodes the intruders.

    forward(observation [..., 5], intruders [..., K, 7], intruder_mask [..., K]) ->
    (logits [..., n_actions], value [..., 1]). The leading dims normally end in the aircraft slot dim M.
    own_dim / int_dim: the observation's widths (envs/features.py widths(env.features): 5 / 7 paper, 5 / 17
    relative, own_dim + 3 with an advisory lever on; ModelConfig.net_kwargs passes the run's).
    """

    def __init__(
        self,
        summary_dim: int,
        own_dim: int = 5,
        int_dim: int = 7,
        enc_dim: int = 128,
        hidden_dim: int = 256,
        n_actions: int = 3,
        negative_slope: float = 0.2,
    ):
        super().__init__()
        self.n_actions = n_actions
        self.own_encoder = nn.Sequential(nn.Linear(own_dim, enc_dim), nn.LeakyReLU(negative_slope))
        self.int_encoder = nn.Sequential(nn.Linear(int_dim, enc_dim), nn.LeakyReLU(negative_slope))
        # Actor and critic share every layer (the paper's single network); only the output node differs.
        self.trunk = nn.Sequential(
            nn.Linear(enc_dim + summary_dim, hidden_dim),
            nn.LeakyReLU(negative_slope),
            nn.Linear(hidden_dim, hidden_dim),
            nn.LeakyReLU(negative_slope),
        )
        self.head = nn.Linear(hidden_dim, n_actions + 1)

    def summarize(self, s, own, intruders, mask):
        """s [N, enc] encoded ownship, own [N, 5] raw ownship, intruders [N, K, 7] raw (padding zeroed),
        mask [N, K] -> [N, summary_dim]. A row without intruders must give a finite vector."""
        raise NotImplementedError

    def forward(self, observation, intruders, intruder_mask):
        lead = observation.shape[:-1]
        k = intruders.shape[-2]
        own = observation.reshape(-1, observation.shape[-1])
        n = own.shape[0]  # explicit: with K = 0 a reshape(-1, 0, ...) would be ambiguous
        intr = intruders.reshape(n, k, intruders.shape[-1])
        mask = intruder_mask.reshape(n, k).bool()
        if k == 0:  # an all-empty batch: one padded row keeps every summarizer on its normal path
            intr = intr.new_zeros(intr.shape[0], 1, intr.shape[-1])
            mask = mask.new_zeros(mask.shape[0], 1)
        # Zero the padding before any arithmetic: whatever it held (even inf/nan) then cannot leak into
        # the outputs or, through 0 * nan, into the weight gradients.
        intr = intr.masked_fill(~mask.unsqueeze(-1), 0.0)
        s = self.own_encoder(own)
        hidden = self.trunk(torch.cat([s, self.summarize(s, own, intr, mask)], dim=-1))
        with torch.autocast(hidden.device.type, enabled=False):  # under bf16 autocast: logits and value in fp32,
            out = self.head(hidden.float())  # so PPO's probability ratio is not bf16 rounding (~1e-2)
        logits, value = out.split([self.n_actions, 1], dim=-1)
        return logits.reshape(*lead, self.n_actions), value.reshape(*lead, 1)
