"""`python -m atc_torchrl <command> ARGS...`: one of the commands of atc_torchrl/commands/ (COMMANDS), with
its own arguments; `python -m atc_torchrl <command> --help` shows them. Training is `python train.py`."""

import importlib
import sys

from atc_torchrl.commands import COMMANDS


def usage() -> str:
    width = max(map(len, COMMANDS))
    return "\n".join(["usage: python -m atc_torchrl <command> ARGS...  (training: python train.py ...)", "",
                      "commands:", *(f"  {n:<{width}}  {what}" for n, (_, what) in COMMANDS.items())])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in COMMANDS:
        if argv and argv[0] in ("-h", "--help", "help"):
            print(usage())
            return 0
        given = f"unknown command {argv[0]!r}" if argv else "no command given"
        sys.stderr.write(f"error: {given}: choose one of {', '.join(COMMANDS)}\n{usage()}\n")
        return 2
    name, rest = argv[0], argv[1:]
    sys.argv = [sys.argv[0], *rest]  # what Hydra (sweeps, its flags) sees: the command's own arguments
    return importlib.import_module(COMMANDS[name][0]).main(rest)


if __name__ == "__main__":
    sys.exit(main())
