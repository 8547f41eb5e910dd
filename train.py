"""Train D2MAV-A (or a baseline) with PPO. Examples:

    python train.py                                  # case A, a short default budget
    python train.py +case=C collector.workers=30     # the paper's 30 parallel workers, case C
    python train.py -m +case=A,B algo.lr=1e-4,3e-4   # a Hydra sweep
    python train.py -m hydra/sweeper=score 'algo.lr=interval(1e-5,1e-3)'   # optuna (the optuna extra)
    python train.py resume=runs/.../checkpoints/last.pt
The run directory holds config.yaml, csv/, wandb/, checkpoints/ and result.json; the last stdout line is the
result JSON.
"""

import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from atc_torchrl.utils.report import emit_result, setup_logging


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    from atc_torchrl.training.loop import train

    from atc_torchrl.errors import ConfigError, WorkerFailure

    setup_logging()
    run_dir = HydraConfig.get().runtime.output_dir
    try:
        result = train(OmegaConf.to_container(cfg, resolve=True), run_dir)
    except ConfigError as exc:  # bad input: one clear line, no traceback
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except WorkerFailure as exc:  # a simulator failed in a worker: its message names the episode and seed
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    result = emit_result(result, run_dir)  # NaN -> null
    # The sweep objective (optuna): the final rolling score; 0 when no episode finished within the budget.
    return result["score_rolling"] if result["score_rolling"] is not None else 0.0


if __name__ == "__main__":
    main()
