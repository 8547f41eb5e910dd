"""The command layer: what a user runs, and the frame every command shares (app.py: composition, preflight
checks, one-line errors, exit codes).

    python train.py ...                          # commands/train.py (the root train.py is its Hydra entry)
    python -m atc_torchrl evaluate ...           # commands/evaluate.py
    python -m atc_torchrl replay ...             # commands/replay.py
    python -m atc_torchrl experiments ...        # commands/experiments.py
    python -m atc_torchrl sweeps summarize DIR   # commands/sweeps.py
    python -m atc_torchrl export ...             # commands/export.py
"""

# The commands of `python -m atc_torchrl <command>` (atc_torchrl/__main__.py): name -> (module with a
# main(argv) -> exit code, what it does).
COMMANDS = {
    "evaluate": ("atc_torchrl.commands.evaluate", "evaluate a checkpoint or a scripted policy on fresh episodes"),
    "replay": ("atc_torchrl.commands.replay", "replay one episode of a policy as a GIF and a PNG summary"),
    "experiments": ("atc_torchrl.commands.experiments", "run the paper's experiments (list, ship, ...)"),
    "sweeps": ("atc_torchrl.commands.sweeps", "summarize a Hydra sweep of train.py"),
    "export": ("atc_torchrl.commands.export", "export a trained policy to ONNX or TorchScript (extra: interop)"),
}
