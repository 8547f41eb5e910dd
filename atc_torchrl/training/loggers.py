"""TorchRL's loggers: CSV always, W&B (offline by default), TensorBoard when asked."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from torchrl.record.loggers import CSVLogger

log = logging.getLogger("atc_torchrl")


class MultiLogger:
    def __init__(self, loggers):
        self.loggers = loggers

    def log_scalars(self, metrics: dict, step: int):
        for lg in self.loggers:
            for k, v in metrics.items():
                if v is not None:
                    lg.log_scalar(k, float(v), step=step)

    def log_hparams(self, cfg: dict):
        for lg in self.loggers:
            try:
                lg.log_hparams(cfg)
            except Exception as exc:  # a logger that cannot take nested configs must not stop training
                log.warning("%s.log_hparams failed: %s", type(lg).__name__, exc)

    def close(self):
        for lg in self.loggers:
            exp = getattr(lg, "experiment", None)
            if hasattr(exp, "finish"):
                exp.finish(quiet=True) if "quiet" in exp.finish.__code__.co_varnames else exp.finish()
            elif hasattr(exp, "close"):
                exp.close()


def make_loggers(cfg, run_dir: Path, exp_name: str) -> MultiLogger:
    """cfg: LoggerConfig (atc_torchrl/config.py)."""
    loggers = [CSVLogger(exp_name, log_dir=str(run_dir / "csv"))]
    if cfg.wandb.enabled and cfg.wandb.mode != "disabled":
        loggers.append(_wandb(cfg.wandb, run_dir, exp_name))
    if cfg.tensorboard:
        from torchrl.record.loggers import TensorboardLogger

        loggers.append(TensorboardLogger(exp_name, log_dir=str(run_dir / "tensorboard")))
    return MultiLogger([lg for lg in loggers if lg is not None])


def _wandb(wb, run_dir: Path, exp_name: str):
    from torchrl.record.loggers import WandbLogger

    os.environ.setdefault("WANDB_SILENT", "true")
    kwargs = dict(exp_name=exp_name, save_dir=str(run_dir), project=wb.project)
    if wb.mode == "online":
        try:
            return WandbLogger(offline=False, **kwargs, settings={"init_timeout": wb.timeout_s})
        except Exception as exc:
            log.warning(
                "W&B cannot reach its server (%s: %s). Logging offline instead; upload later with "
                "`wandb sync %s/wandb/offline-run-*`.", type(exc).__name__, str(exc)[:160], run_dir,
            )
    return WandbLogger(offline=True, **kwargs)
