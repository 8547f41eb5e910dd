"""`python -m atc_torchrl.evaluate checkpoint=PATH [case=C] [aircraft=N] ...`: see atc_torchrl/evaluation/cli.py."""

import sys

from atc_torchrl.evaluation.cli import main

if __name__ == "__main__":
    sys.exit(main())
