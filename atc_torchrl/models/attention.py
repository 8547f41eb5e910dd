"""D2MAV-A's network (paper, "Solution Approach" and "Environment Setting").

    s = LeakyReLU(Linear(ownship)),  h_i = LeakyReLU(Linear(intruder_i))        (128 nodes each)
    score_i = s^T W1 h_i   (Luong multiplicative, bilinear: the "linear activation" of the text)
    eta = softmax over the real intruders only,  c = sum_i eta_i h_i,  a = tanh(W2 c)
    [s, a] -> FC 256 -> FC 256 -> 4 nodes (3 action logits + 1 value), LeakyReLU(0.2) on hidden layers.
"""

import torch
from torch import nn

from .common import IntruderPolicyNet, init_weights


class D2MAVANet(IntruderPolicyNet):
    def __init__(self, own_dim=5, int_dim=7, enc_dim=128, attn_dim=None, hidden_dim=256, n_actions=3,
                 negative_slope=0.2):
        attn_dim = enc_dim if attn_dim is None else attn_dim
        super().__init__(attn_dim, own_dim, int_dim, enc_dim, hidden_dim, n_actions, negative_slope)
        self.W1 = nn.Linear(enc_dim, enc_dim, bias=False)  # score = s^T W1 h
        self.W2 = nn.Linear(enc_dim, attn_dim, bias=False)  # a = tanh(W2 c): no bias, so no intruder -> a = 0
        self.apply(init_weights)

    def attention(self, s, intruders, mask):
        """-> (eta [N, K], c [N, enc]). Masked entries get exactly zero weight; a row without any intruder
        gets eta = 0 and c = 0 (not the NaN a softmax over nothing would give)."""
        h = self.int_encoder(intruders)  # [N, K, E]
        q = s @ self.W1.weight  # (W1^T s): s^T W1 h_i = q . h_i, one mat-vec per aircraft, not per intruder
        scores = (h @ q.unsqueeze(-1)).squeeze(-1)  # [N, K]
        scores = scores.masked_fill(~mask, float("-inf"))  # exp(-inf) = 0 exactly: padding has no weight
        scores = scores.masked_fill(~mask.any(-1, keepdim=True), 0.0)  # keep empty rows finite...
        eta = torch.softmax(scores, dim=-1) * mask  # ...and give them zero weight
        c = (eta.unsqueeze(-2) @ h).squeeze(-2)
        return eta, c

    def summarize(self, s, own, intruders, mask):
        _, c = self.attention(s, intruders, mask)
        return torch.tanh(self.W2(c))
