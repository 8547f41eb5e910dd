"""`python -m atc_torchrl export`: a trained policy as a file that runs outside Python training code.

    python -m atc_torchrl export checkpoint=policies/d2mav_a_case_A_seed0.pt out=policy.onnx
    python -m atc_torchrl export checkpoint=PATH out=policy.onnx exporter=dynamo     # torch.export (onnxscript)
    python -m atc_torchrl export checkpoint=PATH out=policy.ts                        # TorchScript (torch.jit.load)

out's suffix picks the format: .onnx (run it with onnxruntime: atc_torchrl.interop.onnx_policy.OnnxPolicy)
or .ts / .pt (TorchScript). The graph takes observation [N, F_own], intruders [N, K, F_int] and
intruder_mask [N, K] (N aircraft and K intruder columns dynamic) and gives logits [N, 3] and the greedy
action [N] (0 decelerate, 1 hold, 2 accelerate); the file's metadata holds the widths and the checkpoint's
env config (atc_torchrl/interop/onnx_export.py). After writing, the file is checked: on the observations of
`check_steps` steps of the checkpoint's environment (its greedy policy flying), its actions must be the
torch policy's (reported with the largest logit difference; a warning line if any differs). Prints the
result JSON as the last stdout line. A bad argument or a missing or corrupt checkpoint is one `error: ...`
line, exit code 2; a failed write exits with 1 (commands/app.py). Needs the extra: pip install -e ".[interop]".
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from atc_torchrl.commands.app import compose_config, run_command
from atc_torchrl.config import typed
from atc_torchrl.errors import ConfigError
from atc_torchrl.interop.onnx_export import EXPORTERS

log = logging.getLogger("atc_torchrl")
SUFFIXES = {".onnx": "onnx", ".ts": "torchscript", ".pt": "torchscript"}


@dataclass
class ExportConfig:
    checkpoint: Optional[str] = None  # a .pt file written by train.py, or a shipped policy (policies/*.pt)
    out: str = "policy.onnx"  # .onnx: ONNX; .ts or .pt: TorchScript
    # ONNX only. trace: torch's TorchScript-based exporter (well under a second, nothing beyond torch);
    # dynamo: the torch.export-based one (torch's default; 10-20 s, needs onnxscript). The same graph here.
    exporter: str = "trace"
    opset: int = 18  # the ONNX opset
    check_steps: int = 100  # env steps whose observations the file must act on as torch does (0: no check)
    seed: Optional[int] = None  # the check's episodes: env seed derive_seed(seed, "export") (default: the checkpoint's)
    threads: int = 1  # torch and onnxruntime threads

    def __post_init__(self):
        if self.checkpoint is None:
            raise ConfigError("give checkpoint=PATH: a checkpoint or a shipped policy file (policies/*.pt)")
        if Path(self.out).suffix not in SUFFIXES:
            raise ConfigError(f"out = {self.out!r}: end it in .onnx (ONNX) or .ts / .pt (TorchScript)")
        if self.exporter not in EXPORTERS:
            raise ConfigError(f"exporter = {self.exporter!r}: choose one of {list(EXPORTERS)}")
        if isinstance(self.opset, bool) or not isinstance(self.opset, int) or not 14 <= self.opset <= 21:
            raise ConfigError(f"opset = {self.opset!r}: an ONNX opset from 14 to 21 (default 18)")
        for name, low in (("check_steps", 0), ("threads", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ConfigError(f"{name} = {v!r}: must be an integer >= {low}")

    @property
    def format(self) -> str:
        return SUFFIXES[Path(self.out).suffix]


ConfigStore.instance().store(name="base_export", node=ExportConfig)


def _require(opts: ExportConfig):
    """The optional packages this export needs, or one line naming the extra."""
    needed = ["onnx", "onnxruntime"] if opts.format == "onnx" else []
    needed += ["onnxscript"] if opts.format == "onnx" and opts.exporter == "dynamo" else []
    import importlib.util

    missing = [m for m in needed if importlib.util.find_spec(m) is None]
    if missing:
        raise ConfigError(f"export to {opts.format} needs {', '.join(missing)}: pip install -e \".[interop]\"")


def run(cfg: DictConfig, overrides: list[str]) -> dict:
    """Load, export, check -> the result dict (also printed as JSON)."""
    from atc_torchrl.interop.onnx_export import (compare, export_onnx, export_torchscript, metadata,
                                                 recorded_observations)
    from atc_torchrl.interop.policy import TorchPolicy, TorchScriptPolicy, load_network
    from atc_torchrl.utils.report import emit_result
    from atc_torchrl.utils.seeding import derive_seed

    opts: ExportConfig = typed(ExportConfig, cfg)
    _require(opts)
    torch.set_num_threads(opts.threads)
    net, train_cfg = load_network(opts.checkpoint)  # missing or corrupt: one ConfigError (checkpoint.py)
    meta = metadata(net, opts.checkpoint, train_cfg, opts.exporter if opts.format == "onnx" else "torchscript")
    if opts.format == "onnx":
        from atc_torchrl.interop.onnx_policy import OnnxPolicy

        path = export_onnx(net, opts.out, opts.exporter, opts.opset, meta)
        exported = OnnxPolicy(path, threads=opts.threads)
    else:
        path = export_torchscript(net, opts.out, meta)
        exported = TorchScriptPolicy(path)
    seed = train_cfg.seed if opts.seed is None else opts.seed
    result = {"checkpoint": opts.checkpoint, "out": str(path), "format": opts.format, "bytes": path.stat().st_size,
              "model": train_cfg.model.name, "own_features": int(meta["own_features"]),
              "int_features": int(meta["int_features"]), "min_intruders": int(meta["min_intruders"]),
              "exporter": meta["exporter"], "opset": opts.opset if opts.format == "onnx" else None}
    if opts.check_steps:
        observations = recorded_observations(net, train_cfg.env, opts.check_steps, derive_seed(seed, "export"))
        check = compare(TorchPolicy(net), exported, observations)
        result["check"] = {"steps": opts.check_steps, "case": train_cfg.env.case, **check}
        if not check["actions_equal"]:
            log.warning("the exported policy's actions differ from torch's on %d of %d aircraft-steps",
                        check["rows"] - check["equal_actions"], check["rows"])
        log.info("%s: actions = torch's on %d/%d aircraft-steps, largest logit difference %.2g", path,
                 check["equal_actions"], check["rows"], check["max_abs_logit_diff"])
    return emit_result(result, None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    return run_command(argv, __doc__, ExportConfig, "ExportConfig in atc_torchrl/commands/export.py",
                       lambda a: compose_config(a, "base_export"), run)


if __name__ == "__main__":
    sys.exit(main())
