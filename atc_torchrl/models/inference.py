"""The advisory path: greedy actions of a trained network from the observation tensors, fast.

`Advisor(net)(observation, intruders, intruder_mask, mask)` -> actions [..., M], the argmax of the logits on
every active slot and 0 on empty ones: the actions of `LogitsPolicy(net, greedy=True)` (tests/test_inference.py
checks torch.equal on real observations). What it does differently (its speed:
scripts/benchmark_latency.py):

- one static-shape graph per (rows, intruder columns) bucket: the active rows rounded up to an eighth of
  their power of two, the real intruder width up to a power of two (at most K). Each is compiled with
  inductor's weight freezing: the weights become constants prepacked for MKL, the biases and LeakyReLUs fuse
  into small C++ kernels, the attention's masking, softmax and two mat-vecs into one. (A dynamic row count
  would make inductor call oneDNN's generic linear instead of MKL's packed one: slower.)
- the active-slot gather and the argmax run inside that graph; when the row bucket would reach the slot
  count (a full sector) the graph runs every slot and zeroes the empty ones' actions instead, with no
  gather or scatter. One host sync a call (active count and width), no TensorDict, no values.

Padding columns carry exactly zero attention weight, so a wider bucket changes the logits only by float
reduction order (~1e-7), not the argmax of real observations; padding rows compute slot 0 and are dropped.
Each graph copies the weights when it compiles (first call of its bucket): build a new Advisor after
changing the network's weights. Made for a live sector (few shapes, many calls); evaluation's LogitsPolicy
does not use it: there the active count sweeps many buckets, and their compiles would take far longer than
the evaluation itself (same actions).

bf16=True runs the network under bf16 autocast (the output layer stays fp32): faster only where the CPU has
AMX / AVX512-BF16, and its actions are not exactly fp32's (benchmark_latency.py --bf16 reports the agreement).
"""

from __future__ import annotations

import types

import torch
import torch._inductor.config  # noqa: F401  (config.patch below)
from torch import nn


def _private_compile(method, **kwargs):
    """torch.compile of a bound method through a private copy of its code: dynamo keeps graphs (and their
    recompile limit) per code object, so Advisors of other nets or shapes share nothing."""
    f = method.__func__
    own = types.FunctionType(f.__code__.replace(), f.__globals__, f.__name__, f.__defaults__, f.__closure__)
    return torch.compile(types.MethodType(own, method.__self__), **kwargs)


def width_bucket(width: int, k: int) -> int:
    """Intruder columns a graph runs for `width` real columns: the next power of two, at most K."""
    return min(k, 1 << max(width - 1, 0).bit_length())


def row_bucket(n: int) -> int:
    """Rows a graph runs for n active aircraft: n rounded up to an eighth of its power of two (>= 8), so
    padding stays <= 12.5 % (or 7 rows): a sector of M >= 64 slots has 8 + 8 log2(M / 64) row buckets."""
    q = max(8, (1 << (n.bit_length() - 1)) // 8)
    return -(-n // q) * q


class Advisor:
    """Greedy advisories of `net` (a bare IntruderPolicyNet, or an ActiveSlotsNet around one).

    compile=False runs the same computation eagerly (no compile time: tests, one-off calls).
    """

    def __init__(self, net: nn.Module, compile: bool = True, bf16: bool = False):
        from atc_torchrl.models.policy import ActiveSlotsNet

        self.net = net.net if isinstance(net, ActiveSlotsNet) else net
        self.bf16 = bf16
        self.compiled = compile
        self._graphs = {}  # (slots, K, rows, intruder columns) -> its compiled graph

    def _greedy(self, observation, intruders, intruder_mask, idx, k: int, active=None):
        """Rows `idx` of the flat [R, ...] observation (idx None: all R, and 0 where not `active`), intruders cut
        to k columns -> argmax [rows]."""
        if idx is not None:
            observation, intruders, intruder_mask = observation[idx], intruders[idx], intruder_mask[idx]
        with torch.autocast(observation.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            logits, _ = self.net(observation, intruders[:, :k], intruder_mask[:, :k])
        greedy = logits.argmax(-1)
        return greedy if active is None else torch.where(active, greedy, 0)

    @torch.no_grad()
    def __call__(self, observation, intruders, intruder_mask, mask) -> torch.Tensor:
        lead, k, slots = mask.shape, intruders.shape[-2], mask.numel()
        flat = mask.reshape(-1)
        imask = intruder_mask.reshape(-1, k)
        # active rows, and the last column holding a real intruder in any row (the env packs them first): one sync
        cols = (imask.any(0) * torch.arange(1, k + 1, device=imask.device)).max() if k else flat.new_zeros(())
        n, width = torch.stack([flat.sum(), cols.to(torch.long)]).tolist()
        if n == 0:
            return torch.zeros(lead, dtype=torch.long, device=mask.device)
        inputs = (observation.reshape(slots, -1), intruders.reshape(slots, k, -1), imask)
        rows, cols = row_bucket(n), width_bucket(width, k)
        if rows >= slots:  # (nearly) every slot active: run them all, no gather or scatter
            return self._graph((slots, k, slots, cols), *inputs, None, cols, flat).view(lead)
        idx = flat.nonzero().squeeze(-1)
        idx_padded = torch.nn.functional.pad(idx, (0, rows - n))  # padding rows compute slot 0, then are dropped
        greedy = self._graph((slots, k, rows, cols), *inputs, idx_padded, cols)[:n]
        return torch.zeros(slots, dtype=torch.long, device=mask.device).index_copy_(0, idx, greedy).view(lead)

    def _graph(self, key, *args):
        """The greedy forward through the compiled graph of this shape (eager with compile=False)."""
        if not self.compiled:
            return self._greedy(*args)
        graph = self._graphs.get(key)
        if graph is not None:
            return graph(*args)
        graph = self._graphs[key] = _private_compile(self._greedy, dynamic=False)  # a new shape: compile it
        with torch._inductor.config.patch(freezing=True):  # weights frozen into the graph as prepacked constants
            return graph(*args)

    def advise(self, td):
        """TensorDict form: writes ("agents", "action") from td's ("agents", ...) observation keys."""
        a = td.get("agents")
        td.set(("agents", "action"), self(a.get("observation"), a.get("intruders"), a.get("intruder_mask"),
                                          a.get("mask")))
        return td
