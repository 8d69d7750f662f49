"""Training diagnostics: every algorithm's update outputs have a curves.csv column, one-run and stacked."""
from __future__ import annotations

import pytest
import torch
from conftest import make_transitions
from tensordict import TensorDict

from torchrl_vfo.evaluation.diagnostics import IntervalMeans, policy_entropy, probe_observations
from torchrl_vfo.evaluation.results import DIAGNOSTIC_COLUMNS
from torchrl_vfo.modules import make_discriminator
from torchrl_vfo.trainers import algorithm_spec, build_algorithm
from torchrl_vfo.trainers.algorithms import make_sampler
from torchrl_vfo.trainers.multirun import StackedRuns, stack_frozen
from torchrl_vfo.trainers.stacked_baselines import StackedBaselineSampler, stack_updaters

ALGORITHMS = ("vfo_bin", "vfo_disc", "awr", "bc", "bco", "smodice", "dilo", "sqil")


def _sampler(name, disc, batch_size=8):
    expert = make_transitions(32, act_dim=None, reward=False, terminated_every=7)
    background = make_transitions(32, terminated_every=5)
    actions = TensorDict(action=torch.rand(32, 2) * 2 - 1, batch_size=[32])
    return make_sampler(algorithm_spec(name), expert, background, batch_size=batch_size, expert_actions=actions,
                        discriminator=disc)


@pytest.mark.parametrize("name", ALGORITHMS)
def test_every_update_output_has_a_column(spec, name):
    names = {c.removeprefix("train_") for c in DIAGNOSTIC_COLUMNS}
    builds = [build_algorithm(name, 3, spec, num_cells=(8,), num_bins=5, pretrain_steps=1) for _ in range(3)]
    disc = make_discriminator(3, (8,)).requires_grad_(False)
    one = builds[2][0].update(_sampler(name, disc).sample())
    assert set(one.keys()) - {"failed"} <= names, set(one.keys()) - names
    engine = stack_updaters([b[0] for b in builds[:2]], **({"seeds": [0, 1]} if name == "sqil" else {}))
    job = StackedRuns(engine, StackedBaselineSampler(_sampler(name, stack_frozen([disc, disc])), seeds=[0, 1]))
    stacked = job.update(job.sample())
    assert set(stacked.keys()) - {"failed"} <= names, set(stacked.keys()) - names
    entropy = policy_entropy(builds[0][1], probe_observations(make_transitions(16), builds[0][1].in_keys, size=4))
    assert 0 < entropy <= 2 * torch.log(torch.tensor(5.0)).item() + 1e-5


def test_interval_means_reset_and_leave_out_what_is_not_finite():
    means = IntervalMeans()
    for step, v in enumerate((1.0, 2.0, float("inf")), 1):
        means.log({"train/value": v, "train/failed": [0.0, 1.0], "train/advantage": [v, 2 * v]}, step)
    out = means.pop()  # the failure's interval keeps what came before it
    assert out == {"train_value": 1.5, "train_advantage": [1.5, 3.0]}
    means.log({"train/value": float("nan"), "train/advantage": [float("nan"), 1.0]}, 4)
    assert means.pop() == {"train_value": None, "train_advantage": [None, 1.0]}
    means.log({"train/value": 4.0}, 5)
    assert means.pop() == {"train_value": 4.0}


def test_probe_refuses_an_empty_dataset():
    with pytest.raises(ValueError, match="empty"):
        probe_observations(make_transitions(4)[:0], ["observation"])
