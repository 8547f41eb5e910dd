"""The train command: the job the root train.py hands to Hydra (a Hydra app, conf/config.yaml). It trains,
writes the run's result JSON as the last stdout line and turns failures into one line and an exit code
(commands/app.py)."""

from __future__ import annotations

import sys

from omegaconf import DictConfig

from atc_torchrl.commands.app import CONF, exit_code, run_app
from atc_torchrl.config import to_train_config

INTERRUPTED = "stopped at once; checkpoints/last.pt is the last periodic save"


def task(cfg: DictConfig) -> float:
    """Train on the composed config -> the sweep objective (optuna): the final rolling score, 0 when no
    episode finished within the budget."""
    from hydra.core.hydra_config import HydraConfig

    from atc_torchrl.training.trainer import train
    from atc_torchrl.utils.report import emit_result, setup_logging

    setup_logging()
    run_dir = HydraConfig.get().runtime.output_dir
    try:
        result = train(to_train_config(cfg), run_dir)
    except (Exception, KeyboardInterrupt) as exc:
        code = exit_code(exc, INTERRUPTED)
        if code is None:
            raise
        sys.exit(code)
    result = emit_result(result, run_dir)  # NaN -> null
    return result["score_rolling"] if result["score_rolling"] is not None else 0.0


def main(config_dir: str = str(CONF)):
    """Preflight (one `error:` line and exit 2 on bad input), then Hydra runs `task`."""
    run_app(task, config_dir, "config", to_train_config)
