"""A trained policy as arrays in, actions out: the form the PettingZoo view, the ONNX runner and the BlueSky
plugin share, and its way back into our own rollouts.

An array policy is called as `policy(observation [N, F_own], intruders [N, K, F_int], intruder_mask [N, K])
-> actions int64 [N]` (0 decelerate, 1 hold, 2 accelerate) for N aircraft, numpy or torch inputs, and has
`logits(...) -> float32 [N, 3]`. `TorchPolicy` and `onnx_policy.OnnxPolicy` are the two.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase

IN_KEYS = ("observation", "intruders", "intruder_mask")  # the network's inputs under "agents" (mask: the slots)


def load_network(path):
    """-> (the bare network of a checkpoint or shipped policy file, in eval mode; its TrainConfig). A missing
    or corrupt file is one ConfigError (checkpoint.py)."""
    from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint

    return network_from_checkpoint(load_checkpoint(path), path)


def _tensor(x, dtype):
    return x.to(dtype) if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x), dtype=dtype)


class TorchPolicy:
    """Greedy actions of a trained network on N aircraft. It runs ActiveSlotsNet's block (intruder padding
    trimmed to the batch's widest real set), so the N aircraft of an env step, in slot order, get the very
    logits and actions that LogitsPolicy(net, greedy=True) gives them in our own rollouts."""

    def __init__(self, net: torch.nn.Module):
        from atc_torchrl.models.policy import ActiveSlotsNet

        self.net = ActiveSlotsNet(net.net if isinstance(net, ActiveSlotsNet) else net, sync_free=False)

    @torch.no_grad()
    def logits(self, observation, intruders, intruder_mask) -> np.ndarray:
        obs, intr = _tensor(observation, torch.float32), _tensor(intruders, torch.float32)
        imask = _tensor(intruder_mask, torch.bool)
        if obs.shape[0] == 0:
            return np.zeros((0, 3), np.float32)
        logits, _ = self.net(obs, intr, imask, torch.ones(obs.shape[0], dtype=torch.bool))
        return logits.numpy()

    def __call__(self, observation, intruders, intruder_mask) -> np.ndarray:
        return self.logits(observation, intruders, intruder_mask).argmax(-1).astype(np.int64)


class TorchScriptPolicy:
    """A TorchScript export (onnx_export.export_torchscript) as an array policy: torch.jit.load, no package
    code needed to run it (libtorch in C++ loads the same file)."""

    def __init__(self, path):
        import json

        from atc_torchrl.errors import ConfigError

        extra = {"atc_torchrl.json": ""}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit's: still the format libtorch loads
                self.module = torch.jit.load(str(path), _extra_files=extra)
        except Exception as exc:  # missing, truncated or not TorchScript
            raise ConfigError(f"TorchScript policy {path}: cannot be loaded ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0][:200]}); export it again") from None
        self.path, self.metadata = path, json.loads(extra["atc_torchrl.json"] or "{}")
        self.own_features, self.int_features = int(self.metadata["own_features"]), int(self.metadata["int_features"])
        self.min_intruders = int(self.metadata["min_intruders"])

    @torch.no_grad()
    def _run(self, inputs, out: int):
        from atc_torchrl.interop.onnx_policy import prepare

        feeds = prepare(self, *inputs)
        if feeds is None:
            return np.zeros((0, 3) if out == 0 else 0, np.float32 if out == 0 else np.int64)
        return self.module(*(torch.from_numpy(feeds[k]) for k in IN_KEYS))[out].numpy()

    def logits(self, observation, intruders, intruder_mask) -> np.ndarray:
        return self._run((observation, intruders, intruder_mask), 0)

    def __call__(self, observation, intruders, intruder_mask) -> np.ndarray:
        return self._run((observation, intruders, intruder_mask), 1)


class TensorDictPolicy(TensorDictModuleBase):
    """Any array policy (TorchPolicy, OnnxPolicy) as a TensorDict policy of our rollouts (`play`,
    `evaluate_policy`): the active slots' rows of ("agents", ...) [E, M, ...] in, ("agents", "action") out
    (HOLD on empty slots: nothing reads them)."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.in_keys = [("agents", k) for k in (*IN_KEYS, "mask")]
        self.out_keys = [("agents", "action")]

    def forward(self, td):
        from atc_torchrl.sim.base import HOLD

        agents = td.get("agents")
        mask = agents.get("mask")
        rows = [agents.get(k)[mask] for k in IN_KEYS]  # [N, ...] in slot order (row-major over episodes)
        action = torch.full(mask.shape, HOLD, dtype=torch.long, device=mask.device)
        if rows[0].shape[0]:
            action[mask] = torch.as_tensor(self.policy(*(r.cpu().numpy() for r in rows)), device=mask.device)
        td.set(("agents", "action"), action)
        return td
