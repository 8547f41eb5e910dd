"""The trained policy inside BlueSky (docs/bluesky_plugin.md): the BlueSky plugin ATCTORCHRL (speed
advisories every decision step, `plugins/atctorchrl.py`, the controller in controller.py and episode.py on the
BlueSky backend's own code, live.py), the same policy as BlueSky's resolution method `RESO D2MAVA`
(resolution.py), scenario files of our episodes (scenario.py) and a headless runner (`python -m
atc_torchrl.bluesky_plugin run ...`).

BlueSky 1.1.1 finds plugins by scanning two folders, its work directory's plugins/ and its own package's (no
entry points; its plugin_path setting is read by nothing), so the plugin reaches it in one of two ways:
`register()` adds `PLUGIN_DIR` to BlueSky's plugin search path in this process (the runner, the tests), and
`python -m atc_torchrl.bluesky_plugin install` copies the plugin file into a work directory's plugins/
(~/bluesky by default: what the `bluesky` command and its GUI read).
"""

from __future__ import annotations

from pathlib import Path

PLUGIN_DIR = Path(__file__).resolve().parent / "plugins"
PLUGIN_FILE = PLUGIN_DIR / "atctorchrl.py"


def register() -> None:
    """Make BlueSky in this process find the ATCTORCHRL plugin: before BlueSky's init, on its search path;
    after it (BlueSky already running), the plugin's entry is added to the ones it found."""
    import bluesky
    import bluesky.plugins

    path = bluesky.plugins.__spec__.submodule_search_locations  # also the package's __path__: imports follow
    if str(PLUGIN_DIR) not in path:
        path.append(str(PLUGIN_DIR))
    if bluesky.traf is not None:  # initialised: its plugin scan is over, scan again keeping what it has
        from bluesky.core.plugin import Plugin

        if "ATCTORCHRL" not in Plugin.plugins:
            found = dict(Plugin.plugins)
            Plugin.find_plugins("sim")
            Plugin.plugins.update(found)
