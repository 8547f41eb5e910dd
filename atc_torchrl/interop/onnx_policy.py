"""An exported policy (onnx_export.py) run by onnxruntime: actions from the same arrays as TorchPolicy.

    policy = OnnxPolicy("policy.onnx")
    actions = policy(observation, intruders, intruder_mask)   # [N, F_own], [N, K, F_int], [N, K] -> int64 [N]
    logits = policy.logits(observation, intruders, intruder_mask)                           # float32 [N, 3]

The file's metadata (`metadata`) says what the graph reads: the ownship and intruder widths, the smallest
intruder count it takes, the env config it was trained with (the observation's settings: intruder slots,
features) and the actions (0 decelerate, 1 hold, 2 accelerate). This module needs numpy and onnxruntime
only: copied alone, it runs a frozen policy with no torch installed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

try:
    from atc_torchrl.errors import ConfigError
except ImportError:  # this file copied alone, outside the package
    class ConfigError(ValueError):
        pass

FORMAT = "atc-torchrl-onnx/1"  # metadata "format" of the files onnx_export.py writes


class OnnxPolicy:
    """Greedy actions (and logits) of an exported policy. threads: onnxruntime's intra-op threads (1: the
    advisory latency of one core, scripts/benchmark_latency.py --onnx)."""

    def __init__(self, path, threads: int = 1):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"ONNX policy {path}: no such file; export one with python -m atc_torchrl export "
                              "checkpoint=PATH out=policy.onnx")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # truncated, or not an ONNX model
            raise ConfigError(f"ONNX policy {path}: cannot be loaded ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0][:200]}); export it again") from None
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        if meta.get("format") != FORMAT:
            raise ConfigError(f"ONNX policy {path}: not written by atc-torchrl's export (no format {FORMAT})")
        self.path = path
        self.metadata = {**meta, "env": json.loads(meta.get("env", "{}"))}
        self.own_features, self.int_features = int(meta["own_features"]), int(meta["int_features"])
        self.min_intruders = int(meta["min_intruders"])

    def logits(self, observation, intruders, intruder_mask) -> np.ndarray:
        feeds = prepare(self, observation, intruders, intruder_mask)
        return np.zeros((0, 3), np.float32) if feeds is None else self.session.run(["logits"], feeds)[0]

    def __call__(self, observation, intruders, intruder_mask) -> np.ndarray:
        feeds = prepare(self, observation, intruders, intruder_mask)
        return np.zeros(0, np.int64) if feeds is None else self.session.run(["action"], feeds)[0]


def prepare(policy, observation, intruders, intruder_mask) -> dict | None:
    """An exported graph's inputs (numpy) for `policy` (its own_features, int_features, min_intruders, path):
    widths checked, trailing intruder columns without a real intruder in any row dropped (padding is exact:
    as ActiveSlotsNet trims), at least min_intruders kept. None for N = 0."""
    obs = np.ascontiguousarray(observation, dtype=np.float32)
    intr = np.asarray(intruders, dtype=np.float32)
    mask = np.asarray(intruder_mask).astype(bool, copy=False)
    if obs.shape[-1] != policy.own_features or intr.shape[-1] != policy.int_features:
        raise ConfigError(f"policy {policy.path}: it reads {policy.own_features} ownship and {policy.int_features} "
                          f"intruder features, got {obs.shape[-1]} and {intr.shape[-1]}: observe with the env "
                          "settings it was trained with (its metadata['env'], e.g. env.features)")
    if obs.shape[0] == 0:
        return None
    real = np.flatnonzero(mask.any(0))
    k = max(int(real[-1]) + 1 if real.size else 1, policy.min_intruders)
    if k > mask.shape[1]:  # fewer intruder columns than the graph takes: zero padding
        pad = k - mask.shape[1]
        intr, mask = np.pad(intr, ((0, 0), (0, pad), (0, 0))), np.pad(mask, ((0, 0), (0, pad)))
    return {"observation": obs, "intruders": np.ascontiguousarray(intr[:, :k]),
            "intruder_mask": np.ascontiguousarray(mask[:, :k])}
