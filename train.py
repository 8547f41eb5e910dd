"""Train D2MAV-A (or a baseline) with PPO. Examples:

    python train.py                                  # case A, a short default budget
    python train.py +case=C collector.workers=30     # the paper's 30 parallel workers, case C
    python train.py -m +case=A,B algo.lr=1e-4,3e-4   # a Hydra sweep
    python train.py -m hydra/sweeper=score 'algo.lr=interval(1e-5,1e-3)'   # optuna (the optuna extra)
    python train.py resume=runs/.../checkpoints/last.pt
The run directory holds config.yaml, train.log, csv/, wandb/, checkpoints/ and result.json; the last stdout
line is the result JSON. Exit codes: 0 done, 1 a failure (one `error:` line), 2 bad input, 130 / 143
interrupted by SIGINT / SIGTERM (checkpoints/last.pt saved). The command: atc_torchrl/commands/train.py.
"""

from pathlib import Path

from atc_torchrl.commands.train import main

if __name__ == "__main__":
    main(str(Path(__file__).resolve().parent / "conf"))
