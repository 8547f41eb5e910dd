""" ATCTORCHRL: atc-torchrl's trained speed advisories (D2MAV-A) every 12 s, and RESO D2MAVA.

PLUGIN ATCTORCHRL, then ATCTORCHRL POLICY <file.pt> (policies/*.pt or a checkpoint), ATCTORCHRL SECTOR
<case A-D | generated:N | sector.yaml> (none: the routes the aircraft fly now). From the next step on every
aircraft on the sector's routes gets a SPD advisory each decision step, as `python -m atc_torchrl evaluate
simulator=bluesky` gives it; RESO D2MAVA makes the same advisories BlueSky's conflict resolution instead.
ATCTORCHRL alone prints the scores. docs/bluesky_plugin.md in atc-torchrl.
"""
from atc_torchrl.bluesky_plugin import resolution  # noqa: F401  (defines RESO D2MAVA)
from atc_torchrl.bluesky_plugin.controller import CONTROLLER


def init_plugin():
    # Every simulation step: a decision when one is due (the env's 12 s, on the plugin's own clock, which
    # IC resets: BlueSky's 12 s timers keep their phase across IC), and the 1 s track of the LOS check.
    config = {
        'plugin_name': 'ATCTORCHRL',
        'plugin_type': 'sim',
        'update_interval': 0.0,
        'preupdate': CONTROLLER.preupdate,
        'update': CONTROLLER.update,
        'reset': CONTROLLER.reset,
    }
    stackfunctions = {
        'ATCTORCHRL': [
            'ATCTORCHRL [POLICY/SECTOR/SCORE/OFF] [file or case]',
            '[txt,string]',
            CONTROLLER.command,
            'atc-torchrl speed advisories: POLICY file, SECTOR case or file, SCORE, OFF',
        ],
    }
    return config, stackfunctions
