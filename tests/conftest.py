"""Shared test settings: one thread (the machine has two shared cores; small tensors gain nothing from more)."""

import logging

import torch

torch.set_num_threads(1)
logging.getLogger("torchrl").setLevel(logging.WARNING)  # check_env_specs logs a success line at INFO
