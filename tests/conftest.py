"""Shared test settings: one thread (the machine has two shared cores; small tensors gain nothing from more)."""

import logging

import pytest
import torch

torch.set_num_threads(1)
logging.getLogger("torchrl").setLevel(logging.WARNING)  # check_env_specs logs a success line at INFO


@pytest.fixture
def project_log(caplog):
    """caplog listening to the project's logger for the whole test, at INFO: that logger does not propagate
    (utils/report.py gives it a stderr handler of its own), so caplog's root handler never sees it."""
    log = logging.getLogger("atc_torchrl")
    level = log.level
    log.setLevel(logging.INFO)  # not the bare attribute: setLevel also clears the logger's cached isEnabledFor
    log.addHandler(caplog.handler)
    yield caplog
    log.removeHandler(caplog.handler)
    log.setLevel(level)
