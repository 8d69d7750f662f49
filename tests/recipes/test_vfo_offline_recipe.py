"""End-to-end smoke tests of recipes/vfo_offline.py on tiny settings (the stacked multi-seed
runs: test_vfo_offline_stacked.py)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from _vfo_offline import RECIPE, ROOT, TINY, run
from hydra import compose, initialize_config_dir


def test_vfo_bin_end_to_end_and_resume(tmp_path, tiny_experts):
    proc = run(tmp_path, tiny_experts, "optim.steps=20", "eval.every=10")
    out = tmp_path / "out"
    res = json.loads((out / "results.json").read_text())
    assert res["steps"] == 20 and res["algorithm"] == "vfo-bin"
    for key in ("return_mean", "return_std", "background_return", "expert_return", "improvement",
                "deterministic_return_mean", "deterministic_return_std", "deterministic_improvement"):
        assert isinstance(res[key], float)
    assert res["deterministic_improvement"] == pytest.approx(
        res["deterministic_return_mean"] - res["background_return"])
    assert "policy mode return" in proc.stdout
    assert (out / "learning_curve.png").stat().st_size > 1000
    assert list((out / "logs").rglob("*.csv")), "CSV logs written"
    assert "trained policy return" in proc.stdout and "background data return" in proc.stdout
    cards = list((tmp_path / "data").rglob("card.json"))
    assert len(cards) == 3  # expert observations, expert actions, background
    obs_card = next(c for c in cards if c.parent.name == "observations")
    assert "action" not in json.loads(obs_card.read_text())["keys"]
    # a longer run with the same output dir resumes from the checkpoint
    run(tmp_path, tiny_experts, "optim.steps=30", "eval.every=10")
    res = json.loads((out / "results.json").read_text())
    assert [h["step"] for h in res["history"]] == [10, 20, 30]
    # other evaluation settings only: the checkpoint is re-evaluated, not trained, and the
    # previous results are kept
    before = (out / "checkpoint.pt").read_bytes()
    run(tmp_path, tiny_experts, "optim.steps=30", "eval.every=10", "eval.exploration=deterministic",
        "eval.final_seed=7")
    res = json.loads((out / "results.json").read_text())
    assert res["eval_exploration"] == "deterministic" and res["eval_seed"] == 7 and res["steps"] == 30
    assert "deterministic_return_mean" not in res  # the primary evaluation is the mode already
    assert (out / "checkpoint.pt").read_bytes() == before
    kept = [json.loads(p.read_text()) for p in out.glob("results.*.json")]
    assert sorted(k["steps"] for k in kept) == [20, 30] and kept[0]["eval_exploration"] == "random"
    # other training settings in the same output dir: refused, checkpoint untouched
    before = (out / "checkpoint.pt").read_bytes()
    env = {**os.environ, "TORCHRL_VFO_DATA": str(tmp_path / "data")}
    cmd = [sys.executable, str(RECIPE), f"data.expert_dir={tiny_experts}", f"output_dir={out}", *TINY,
           "optim.steps=30", "loss.temperature=7"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert proc.returncode != 0 and "loss.temperature" in proc.stderr
    assert (out / "checkpoint.pt").read_bytes() == before


def test_actor_ema_is_evaluated_and_can_be_switched_off(tmp_path, tiny_experts):
    from torchrl_vfo.checkpoint import load_checkpoint

    run(tmp_path, tiny_experts, "optim.steps=10", "eval.every=10", "optim.actor_ema=0.9")
    out = tmp_path / "out"
    assert json.loads((out / "results.json").read_text())["actor_ema"] == 0.9
    assert "actor_average" in load_checkpoint(out / "checkpoint.pt")["updater"]
    # the trained (not averaged) weights of the same checkpoint: re-evaluated, not trained
    before = (out / "checkpoint.pt").read_bytes()
    run(tmp_path, tiny_experts, "optim.steps=10", "eval.every=10", "optim.actor_ema=null")
    assert json.loads((out / "results.json").read_text())["actor_ema"] is None
    assert (out / "checkpoint.pt").read_bytes() == before


def test_external_minari_expert_source_is_one_config_change(tmp_path, tiny_experts):
    """A (locally created) Minari expert dataset replaces the shipped expert's rollouts."""
    from torchrl_vfo.data.interop import write_minari
    from torchrl_vfo.data.rollout import rollout_episodes

    data, _ = rollout_episodes("HalfCheetah-v5", None, 3, num_envs=3, seed=5)
    write_minari(data, "local/halfcheetah/expert-v0", task="HalfCheetah-v5", minari_root=tmp_path / "minari")
    run(tmp_path, tiny_experts, "data.expert_source=minari:local/halfcheetah/expert-v0",
        f"data.minari_root={tmp_path / 'minari'}", "optim.steps=10", "eval.every=10")
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    assert res["expert_return"] == pytest.approx(float(data["next", "reward"].sum()) / 3, rel=1e-4)
    assert list((tmp_path / "data" / "imported").glob("minari_*_demos_n3/observations/card.json"))


def test_wandb_logger_offline(tmp_path, tiny_experts):
    run(tmp_path, tiny_experts, "logger.backend=wandb", "optim.steps=10", "eval.every=10")
    assert list((tmp_path / "out" / "logs").rglob("*.wandb")), "an offline W&B run was written"


@pytest.mark.parametrize("reward", ["disc", "env"])
def test_other_rewards_end_to_end(tmp_path, tiny_experts, reward):
    run(tmp_path, tiny_experts, f"loss.reward={reward}", "optim.steps=10", "eval.every=10",
        "network.head=tanh_normal", "network.encoder=multiscale")
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    assert res["algorithm"] == ("vfo-disc" if reward == "disc" else "awr-oracle")
    if reward == "disc":
        assert (tmp_path / "out" / "discriminator.pt").exists()


def cfg_with(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        return compose("vfo_offline", overrides=list(overrides))


@pytest.mark.parametrize(
    "override,match",
    [
        ("loss.reward=gail", "loss.reward"),
        ("loss.alpha=1.5", "alpha"),
        ("optim.steps=0", "optim.steps"),
        ("data.bc_demos=100", "bc_demos"),
        ("env.task=Pong-v5", "env.task='Pong-v5': expected a known task"),
        ("env.seeds=[1,1]", "env.seeds=\\[1, 1\\]: expected a non-empty list of distinct integers"),
        ("env.seeds=[]", "env.seeds"),
        ("precision=bf16", "precision=bf16 needs the stacked engine"),
        ("precision=fp16", "precision='fp16': expected one of 'fp32', 'bf16'"),
        ("env.seeds=[0,1] optim.actor_ema=0.9", "the stacked engine does not average"),
    ],
)
def test_bad_config_fails_before_any_work(override, match):
    sys.path.insert(0, str(ROOT / "recipes"))
    import utils

    with pytest.raises(ValueError, match=match):
        utils.check_config(cfg_with(*override.split()))


def test_a_cold_and_a_warm_data_cache_give_the_same_run(tmp_path, tiny_experts):
    """Building the datasets draws from the global RNG; loading them does not. The training is
    seeded after the data, so both runs start from the same weights and draw the same batches."""
    from torchrl_vfo.checkpoint import load_checkpoint

    # a fixed thread count: the float rounding of CPU kernels depends on it (docs/guarantees.md)
    run(tmp_path, tiny_experts, "optim.steps=10", "eval.every=10", "threads=1", out="cold")
    cards = {c: c.stat().st_mtime_ns for c in (tmp_path / "data").rglob("card.json")}
    run(tmp_path, tiny_experts, "optim.steps=10", "eval.every=10", "threads=1", out="warm")
    assert {c: c.stat().st_mtime_ns for c in cards} == cards  # the second run built nothing
    cold, warm = (load_checkpoint(tmp_path / d / "checkpoint.pt") for d in ("cold", "warm"))
    torch.testing.assert_close(warm["updater"], cold["updater"], rtol=0, atol=0)
    assert torch.equal(warm["rng"], cold["rng"]) and warm["history"] == cold["history"]
    res = [json.loads((tmp_path / d / "results.json").read_text()) for d in ("cold", "warm")]
    assert res[0]["return_mean"] == res[1]["return_mean"]


def csv_steps(out):
    """{metric: [logged steps]} of the run's CSV logs."""
    steps = {}
    for path in (out / "logs").rglob("*.csv"):
        name = str(path.relative_to(path.parents[1]))  # e.g. train/loss_value.csv
        steps[name] = [int(float(line.split(",")[0])) for line in path.read_text().splitlines()]
    return steps


def test_a_resumed_run_logs_no_step_twice(tmp_path, tiny_experts):
    """A run killed after logging steps 15 and 20 but before checkpointing step 20 resumes from
    step 10 and re-runs them: their old rows are dropped first, so each step is logged once."""
    out = tmp_path / "out"
    run(tmp_path, tiny_experts, "optim.steps=10", "eval.every=10")
    step10 = (out / "checkpoint.pt").read_bytes()
    run(tmp_path, tiny_experts, "optim.steps=20", "eval.every=10")
    (out / "checkpoint.pt").write_bytes(step10)  # as if killed before the step-20 checkpoint
    run(tmp_path, tiny_experts, "optim.steps=20", "eval.every=10")
    steps = csv_steps(out)
    assert steps["train/loss_value.csv"] == [5, 10, 15, 20]
    assert steps["eval/return_mean.csv"] == [10, 20]
    assert steps["final/return_mean.csv"] == [20]
    assert all(len(v) == len(set(v)) for v in steps.values()), steps
    # a fresh start (resume=false) keeps the previous logs aside, like the checkpoint
    run(tmp_path, tiny_experts, "optim.steps=5", "eval.every=5", "resume=false")
    assert csv_steps(out)["train/loss_value.csv"] == [5]
    assert len(list(out.glob("logs.bak-*"))) == 1 and len(list(out.glob("checkpoint.pt.bak-*"))) == 1


def test_a_second_writer_of_a_run_directory_is_refused(tmp_path, tiny_experts):
    from torchrl_vfo.checkpoint import exclusive_lock

    out = tmp_path / "out"
    with exclusive_lock(out):  # this test process is the first writer
        proc = run(tmp_path, tiny_experts, "optim.steps=10", "eval.every=10", check=False)
    assert proc.returncode != 0
    assert f"is in use by another process (PID {os.getpid()}" in proc.stderr, proc.stderr[-2000:]
    assert not (out / "config.yaml").exists() and not (tmp_path / "data").exists()
    run(tmp_path, tiny_experts, "optim.steps=10", "eval.every=10")  # once it is released
