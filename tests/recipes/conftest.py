"""Fixtures of the recipe tests."""
from __future__ import annotations

import pytest
import torch

from torchrl_vfo.data import save_expert
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.modules import make_tanh_normal_actor


@pytest.fixture(scope="module")
def expert_dir(tmp_path_factory):
    """An untrained 16-unit HalfCheetah-v5 'expert' (a fast stand-in for the shipped one)."""
    path = tmp_path_factory.mktemp("expert")
    torch.manual_seed(0)
    actor = make_tanh_normal_actor(17, action_spec_for("HalfCheetah-v5"), (16,))
    save_expert(path, actor, {"task": "HalfCheetah-v5", "num_cells": [16], "return_mean": 0.0})
    return path
