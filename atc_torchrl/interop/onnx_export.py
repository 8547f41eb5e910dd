"""A trained policy out of Python training code: ONNX (onnxruntime: onnx_policy.OnnxPolicy) or TorchScript.

The graph takes observation [N, F_own] float32, intruders [N, K, F_int] float32 and intruder_mask [N, K]
bool, N aircraft and K intruder columns both dynamic, and gives logits [N, 3] float32 and action [N] int64
(the greedy advisory: 0 decelerate, 1 hold, 2 accelerate). The command is `python -m atc_torchrl export`.

Exporters (ONNX): "trace", torch's TorchScript-based exporter (torch.onnx.export(dynamo=False): well under a
second, nothing beyond torch; deprecated upstream, present in the pinned torch 2.13), or "dynamo" (the
torch.export-based one, torch's default: needs onnxscript, 10-20 s on a 2-core CPU). Both give the same graph here.
Two pieces of the baselines have no ONNX form and are swapped for exact equivalents while exporting
(`_exportable`): the stable argsort that ranks the intruders (D2MA, D2MAV) becomes a rank count and its
inverse, and D2MAV's LSTM runs over every column read at each row's length instead of over packed
sequences (the LSTM is causal: the same final states).
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import torch
from torch import nn

from atc_torchrl.errors import ConfigError, WriteError
from atc_torchrl.interop.onnx_policy import FORMAT

INPUTS, OUTPUTS = ("observation", "intruders", "intruder_mask"), ("logits", "action")
EXPORTERS = ("trace", "dynamo")  # the ONNX exporters (module docstring)


class Greedy(nn.Module):
    """The bare network as the exported function: (observation, intruders, intruder_mask) -> (logits, action)."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, observation, intruders, intruder_mask):
        logits, _ = self.net(observation, intruders, intruder_mask)
        return logits, logits.argmax(-1)


def _rank_sort(key, mask, closest_last=False):
    """baselines.sort_intruders without a sort (ONNX has no stable one): each column's rank is the number
    of columns before it (smaller key, or an equal key at a smaller index), and the order is the inverse of
    the ranks. Exactly the stable argsort's order, ties included; [N, K, K] comparisons, K <= 20 or so."""
    k = (-key if closest_last else key).masked_fill(~mask, float("inf"))
    col = torch.arange(k.shape[-1], device=k.device)
    ki, kj = k.unsqueeze(-1), k.unsqueeze(-2)  # [N, K, 1] this column, [N, 1, K] every other
    before = (kj < ki) | ((kj == ki) & (col.unsqueeze(0) < col.unsqueeze(1)))
    rank = before.sum(-1)
    return torch.zeros_like(rank).scatter(-1, rank, col.expand_as(rank))


@contextlib.contextmanager
def _exportable():
    """The baselines' two unexportable pieces swapped for exportable equivalents (module docstring)."""
    from atc_torchrl.models import baselines

    sort, final = baselines.sort_intruders, baselines.lstm_final_state
    baselines.sort_intruders = _rank_sort
    baselines.lstm_final_state = lambda lstm, h, lengths, packed=True: final(lstm, h, lengths, packed=False)
    try:
        yield
    finally:
        baselines.sort_intruders, baselines.lstm_final_state = sort, final


def min_intruders(net: nn.Module) -> int:
    """The fewest intruder columns the graph takes: D2MA picks its n_closest columns (traced without the pad
    for fewer), every other network one (an empty set is a column of padding). OnnxPolicy pads up to it."""
    return max(1, int(getattr(net, "n_closest", 1)))


def example_inputs(net: nn.Module, rows: int = 4) -> tuple:
    """Inputs to trace with: a few aircraft, one column more than min_intruders, some of them real."""
    own, intr = net.own_encoder[0].in_features, net.int_encoder[0].in_features
    k = min_intruders(net) + 1
    mask = torch.arange(k).expand(rows, k) < torch.arange(1, rows + 1).unsqueeze(-1)
    return torch.zeros(rows, own), torch.zeros(rows, k, intr), mask


def metadata(net: nn.Module, source=None, train_cfg=None, exporter: str = "trace") -> dict:
    """What a user of the file needs to feed it (OnnxPolicy reads it back)."""
    own, intr = net.own_encoder[0].in_features, net.int_encoder[0].in_features
    meta = {"format": FORMAT, "own_features": own, "int_features": intr, "min_intruders": min_intruders(net),
            "actions": "0 decelerate, 1 hold, 2 accelerate", "inputs": ",".join(INPUTS), "outputs": ",".join(OUTPUTS),
            "exporter": exporter, "torch": torch.__version__, "source": str(source or "")}
    if train_cfg is not None:
        meta.update(model=train_cfg.model.name, env=json.dumps(asdict(train_cfg.env)), seed=train_cfg.seed)
    return {k: str(v) for k, v in meta.items()}


def _write(path: Path, write) -> Path:
    """write(tmp) then rename: a failed export leaves no partial file (and the previous one as it was)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise WriteError(f"cannot write {path}: {exc.strerror or exc}; give out=<a writable path>") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path


def export_onnx(net: nn.Module, path, exporter: str = "trace", opset: int = 18, meta: dict | None = None) -> Path:
    """The network as an ONNX file with dynamic aircraft and intruder counts and its metadata."""
    import warnings

    import onnx

    if exporter not in EXPORTERS:
        raise ConfigError(f"exporter = {exporter!r}: choose one of {EXPORTERS}")
    model = Greedy(net).eval()
    args = example_inputs(net)

    def write(tmp):
        with _exportable(), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the trace exporter's deprecation and tracer warnings (see docstring)
            if exporter == "trace":
                axes = {"observation": {0: "aircraft"}, "intruders": {0: "aircraft", 1: "intruders"},
                        "intruder_mask": {0: "aircraft", 1: "intruders"}, "logits": {0: "aircraft"},
                        "action": {0: "aircraft"}}
                torch.onnx.export(model, args, str(tmp), dynamo=False, input_names=list(INPUTS),
                                  output_names=list(OUTPUTS), dynamic_axes=axes, opset_version=opset)
            else:
                n, k = torch.export.Dim("aircraft"), torch.export.Dim("intruders", min=min_intruders(net))
                shapes = {"observation": {0: n}, "intruders": {0: n, 1: k}, "intruder_mask": {0: n, 1: k}}
                torch.onnx.export(model, args, str(tmp), dynamo=True, input_names=list(INPUTS),
                                  output_names=list(OUTPUTS), dynamic_shapes=shapes, opset_version=opset,
                                  external_data=False, verbose=False)
        proto = onnx.load(str(tmp))
        for key, value in (meta or metadata(net, exporter=exporter)).items():
            proto.metadata_props.add(key=key, value=value)
        onnx.checker.check_model(proto)
        onnx.save(proto, str(tmp))

    return _write(Path(path), write)


def export_torchscript(net: nn.Module, path, meta: dict | None = None) -> Path:
    """The network as a traced TorchScript module (torch.jit.load(path), or libtorch in C++); the metadata as
    the extra file "atc_torchrl.json"."""
    import warnings

    with _exportable(), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's warnings on the shape branches (min_intruders)
        module = torch.jit.trace(Greedy(net).eval(), example_inputs(net))
    extra = {"atc_torchrl.json": json.dumps(meta or metadata(net, exporter="torchscript"))}
    return _write(Path(path), lambda tmp: torch.jit.save(module, str(tmp), _extra_files=extra))


def recorded_observations(net: nn.Module, env_cfg, steps: int, seed: int = 0) -> list[tuple]:
    """The active aircraft's inputs (observation, intruders, intruder_mask as numpy) of `steps` steps of an
    episode stream of `env_cfg` flown by the network's greedy actions: real observations to compare on."""
    from atc_torchrl import make_env
    from atc_torchrl.evaluation.rollout import LogitsPolicy

    cfg = env_cfg if isinstance(env_cfg, dict) else asdict(env_cfg)
    # the fast simulator flies them whatever the run used: the observation is the same function of the traffic
    env = make_env(num_envs=1, seed=seed, **{**cfg, "simulator": "vector", "bluesky": {}, "compile": False})
    policy, td, out = LogitsPolicy(net, greedy=True), env.reset(), []
    for _ in range(steps):
        a, mask = td.get("agents"), td.get(("agents", "mask"))
        out.append(tuple(a.get(k)[mask].numpy() for k in INPUTS))
        _, td = env.step_and_maybe_reset(policy(td))
    return out


def compare(reference, exported, observations) -> dict:
    """Agreement of two array policies on recorded observations: rows, equal actions, largest logit gap."""
    import numpy as np

    rows = same = 0
    gap = 0.0
    for inputs in observations:
        la, lb = reference.logits(*inputs), exported.logits(*inputs)
        rows += la.shape[0]
        same += int((reference(*inputs) == exported(*inputs)).sum())
        gap = max(gap, float(np.abs(la - lb).max())) if la.size else gap
    return {"rows": rows, "equal_actions": same, "actions_equal": same == rows, "max_abs_logit_diff": gap}
