"""docs/ARCHITECTURE.md and the registries agree: every registered policy, simulator, experiment and command
is named on the page, every module path it names exists, and its worked example of a scripted policy runs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from atc_torchrl.commands import COMMANDS
from atc_torchrl.envs.simulators import SIMULATORS
from atc_torchrl.experiments.registry import EXPERIMENTS
from atc_torchrl.models import registry

ROOT = Path(__file__).resolve().parents[1]
DOC = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
NAMES = {"network": registry.NETWORKS, "scripted policy": registry.SCRIPTED, "simulator": SIMULATORS,
         "experiment": EXPERIMENTS, "command": COMMANDS}


@pytest.mark.parametrize("kind", NAMES)
def test_every_registered_name_is_on_the_page(kind):
    missing = [n for n in NAMES[kind] if f"`{n}`" not in DOC]
    assert not missing, f"docs/ARCHITECTURE.md does not name the {kind}(s) {missing}: add them (Registries)"


def test_every_path_the_page_names_exists():
    """A path from the repository root, the package or docs/; a bare file name (a table row's module) anywhere
    in the package. The worked example's new file is left out."""
    text = DOC[:DOC.index("### Worked example")]
    paths = {p for p in re.findall(r"`([\w./-]+\.(?:py|yaml|md)|[\w./-]+/)`", text) if "<" not in p}
    assert len(paths) > 20, sorted(paths)
    bases = (ROOT, ROOT / "atc_torchrl", ROOT / "docs", ROOT / "docs" / "reference")
    package = {f.name for f in (ROOT / "atc_torchrl").rglob("*.py")}
    missing = sorted(p for p in paths if not any((b / p).exists() for b in bases)
                     and not ("/" not in p and p in package))
    assert not missing, f"docs/ARCHITECTURE.md names paths that do not exist: {missing}"


def test_the_registries_point_at_real_modules():
    import importlib

    for name, (module, _) in COMMANDS.items():
        assert callable(importlib.import_module(module).main), name
    for name, module in EXPERIMENTS.items():
        assert importlib.import_module(module).NAME == name
    models = {p.stem for p in (ROOT / "conf" / "model").glob("*.yaml")}
    assert models == set(registry.NETWORKS), "every network has its conf/model/<name>.yaml and no other"


def test_the_dispatcher_lists_its_commands_on_a_bad_one(capsys):
    from atc_torchrl.__main__ import main

    assert main([]) == 2 and main(["nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no command given") and all(n in err for n in COMMANDS)


def test_the_worked_example_of_a_scripted_policy_runs(monkeypatch, capsys, tmp_path):
    """The page's code, as a user writes it: the class and its registry entry; then evaluate plays it."""
    import json

    from atc_torchrl.commands.evaluate import main

    example = DOC[DOC.index("### Worked example: a scripted policy"):]
    cls_code, entry_code = re.findall(r"```python\n(.*?)```", example, re.S)[:2]
    ns = {}
    exec(cls_code.replace("from ..sim.base", "from atc_torchrl.sim.base"), ns)
    entry = re.search(r'"(\w+)": (Scripted\(.*\)),', entry_code)
    monkeypatch.setitem(registry.SCRIPTED, entry.group(1),
                        eval(entry.group(2), {"Scripted": registry.Scripted, **ns}))
    assert main([f"policy={entry.group(1)}", "episodes=2", "num_envs=2", "aircraft=4", "env.compile=false",
                 "progress=false", f"out={tmp_path}"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["policy"] == "slow" and r["scripted"]["action_fraction"]["decelerate"] == 1.0
