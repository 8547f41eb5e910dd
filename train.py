"""Train D2MAV-A (or a baseline) with PPO. Examples:

    python train.py                                  # case A, a short default budget
    python train.py +case=C collector.workers=30     # the paper's 30 parallel workers, case C
    python train.py -m +case=A,B algo.lr=1e-4,3e-4   # a Hydra sweep
    python train.py -m hydra/sweeper=score 'algo.lr=interval(1e-5,1e-3)'   # optuna (the optuna extra)
    python train.py resume=runs/.../checkpoints/last.pt
The run directory holds config.yaml, train.log, csv/, wandb/, checkpoints/ and result.json; the last stdout
line is the result JSON. Exit codes: 0 done, 1 a failure (one `error:` line), 2 bad input, 130 / 143
interrupted by SIGINT / SIGTERM (checkpoints/last.pt saved).
"""

import sys
from pathlib import Path

from omegaconf import DictConfig

from atc_torchrl.cli import run_app
from atc_torchrl.config import to_train_config

CONF = str(Path(__file__).resolve().parent / "conf")


def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    from atc_torchrl.errors import ConfigError, Interrupted, TrainingDiverged, WorkerFailure, WriteError
    from atc_torchrl.training.trainer import train
    from atc_torchrl.utils.report import emit_result, setup_logging

    setup_logging()
    run_dir = HydraConfig.get().runtime.output_dir
    try:
        result = train(to_train_config(cfg), run_dir)
    except ConfigError as exc:  # bad input: one clear line, no traceback
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except (WorkerFailure, TrainingDiverged, WriteError) as exc:  # the message names the cause and what is kept
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    except OSError as exc:  # a log or result write failed (disk full, read-only): checkpoints are atomic
        print(f"error: cannot write {exc.filename or 'an output'}: {exc.strerror or exc}", file=sys.stderr)
        sys.exit(1)
    except Interrupted as exc:
        print(str(exc), file=sys.stderr)
        sys.exit(128 + exc.signum)
    except KeyboardInterrupt:  # a second Ctrl-C: stop now (the last periodic checkpoint stays)
        print("interrupted: stopped at once; checkpoints/last.pt is the last periodic save", file=sys.stderr)
        sys.exit(130)
    result = emit_result(result, run_dir)  # NaN -> null
    # The sweep objective (optuna): the final rolling score; 0 when no episode finished within the budget.
    return result["score_rolling"] if result["score_rolling"] is not None else 0.0


if __name__ == "__main__":
    run_app(main, CONF, "config", to_train_config)
