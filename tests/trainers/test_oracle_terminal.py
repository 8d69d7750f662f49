"""The AWR oracle's terminal states have value 0; VfO's keep the paper's r / (1 - gamma)."""
from __future__ import annotations

import pytest
import torch
from conftest import OBS, make_transitions
from omegaconf import OmegaConf

from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.trainers.algorithms import ALGORITHMS, build_algorithm

GAMMA = 0.99


@pytest.mark.parametrize("name, bootstrap", [("vfo_bin", True), ("vfo_disc", True), ("awr", False), ("sqil", True)])
def test_terminal_convention_per_algorithm(name, bootstrap):
    assert ALGORITHMS[name].terminal_bootstrap is bootstrap
    updater, _ = build_algorithm(name, OBS, action_spec_for("HalfCheetah-v5"), num_cells=(8,), gamma=GAMMA)
    loss = updater.value_loss if hasattr(updater, "value_loss") else updater.loss
    assert loss.terminal_bootstrap is bootstrap


def test_oracle_terminal_target_is_the_reward_alone():
    """A fall (terminated) with reward r: the oracle's target is r, not r / (1 - gamma)."""
    updater, _ = build_algorithm("awr", OBS, action_spec_for("HalfCheetah-v5"), num_cells=(8,), gamma=GAMMA)
    td = make_transitions(6, terminated_every=2)
    td["next", "reward"] = torch.full((6, 1), 2.0)
    with torch.no_grad():
        meta = updater.value_loss.value_loss(td)[1]
    terminated = td["next", "terminated"].squeeze(-1)
    torch.testing.assert_close(meta["target_value"][terminated], torch.full((3,), 2.0))
    vfo, _ = build_algorithm("vfo_bin", OBS, action_spec_for("HalfCheetah-v5"), num_cells=(8,), gamma=GAMMA)
    with torch.no_grad():
        meta = vfo.value_loss.value_loss(td)[1]
    torch.testing.assert_close(meta["target_value"][terminated], torch.full((3,), 2.0 / (1 - GAMMA)))


@pytest.mark.parametrize("reward, setting, expected", [
    ("bin", "auto", True), ("disc", "auto", True), ("env", "auto", False),
    ("env", True, True), ("bin", False, False),
])
def test_recipe_terminal_bootstrap(reward, setting, expected):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "recipes"))
    import utils

    cfg = OmegaConf.create({"loss": {"reward": reward, "terminal_bootstrap": setting}})
    assert utils.terminal_bootstrap(cfg) is expected
    with pytest.raises(ValueError, match="terminal_bootstrap"):
        utils.terminal_bootstrap(OmegaConf.create({"loss": {"reward": reward, "terminal_bootstrap": "yes"}}))


def success_terminated(n=8):
    """Two 4-step episodes of a success-terminated task (robosuite): the second ends in a success
    (terminated, sparse reward 1), the first at the horizon (truncated)."""
    td = make_transitions(n)
    last = (torch.arange(n) % 4 == 3).unsqueeze(-1)
    terminated = last & (torch.arange(n) >= 4).unsqueeze(-1)
    td["next", "terminated"], td["next", "truncated"], td["next", "done"] = terminated, last & ~terminated, last
    td["next", "reward"] = terminated.float()
    return td


def test_success_terminations_bootstrap_for_vfo_and_stay_terminal_for_the_oracle():
    """On a success-terminated task the paper's r / (1 - gamma) would give a background success
    VfO-bin's background reward 0 forever; make_sampler makes it a truncation for the algorithms
    with the terminal bootstrap, and leaves the AWR oracle's (reward 1 at the success) alone."""
    from torchrl_vfo.data import terminations_as_truncations
    from torchrl_vfo.data.sibench import is_success_task
    from torchrl_vfo.trainers.algorithms import algorithm_spec, make_sampler

    assert is_success_task("Lift") and not is_success_task("Hopper-v5")
    background, expert = success_terminated(), success_terminated().exclude("action", ("next", "reward"))
    for name, kept in (("vfo_bin", False), ("sqil", False), ("awr", True), ("bc", True)):
        actions = background.select("action") if name == "sqil" else None
        rb = make_sampler(algorithm_spec(name), expert, background, batch_size=64, expert_actions=actions,
                          success_terminations=True)
        batch = rb.sample()
        assert bool(batch["next", "terminated"].any()) is kept, name
        assert bool((batch["next", "truncated"] | batch["next", "terminated"]).any()), name  # the episode ends
        assert torch.equal(batch["next", "done"], batch["next", "terminated"] | batch["next", "truncated"]), name
    assert bool(background["next", "terminated"].any())  # the datasets themselves are kept
    # the value target of the background success: gamma * v(s'), not 0 / (1 - gamma)
    vfo, _ = build_algorithm("vfo_bin", OBS, action_spec_for("Lift"), num_cells=(8,), gamma=GAMMA)
    data = terminations_as_truncations(background)
    data["next", "reward"] = torch.zeros(8, 1)  # VfO-bin's background reward
    shifted = data.clone()
    shifted["observation"] = data["next", "observation"]
    with torch.no_grad():
        meta = vfo.value_loss.value_loss(data)[1]
        v_next = vfo.value_loss.value_loss(shifted)[1]["value"]  # the target network is the value one at first
    success = background["next", "terminated"].squeeze(-1)
    torch.testing.assert_close(meta["target_value"][success], GAMMA * v_next[success])
    assert bool((v_next[success] != 0).all())
    with pytest.raises(KeyError, match="terminated"):
        terminations_as_truncations(background.exclude(("next", "terminated")))
