"""End-to-end tests of recipes/vfo_offline.py's stacked multi-seed runs (``env.seeds``) on tiny
settings: one process, one directory per seed, each resumable alone."""
from __future__ import annotations

import json

import pytest
import torch
from _vfo_offline import run


@pytest.mark.parametrize("reward", ["bin", "disc", "env"])
def test_seeds_train_stacked_in_one_process_and_each_resumes_alone(tmp_path, tiny_experts, reward):
    """env.seeds: one stacked job, one directory per seed (results, curve, logs, a single-run
    checkpoint + config that a one-seed run resumes), and a summary over the seeds."""
    from torchrl_vfo.checkpoint import load_checkpoint

    proc = run(tmp_path, tiny_experts, "env.seeds=[3,5]", "optim.steps=10", "eval.every=5",
               f"loss.reward={reward}")
    out = tmp_path / "out"
    group = json.loads((out / "results.json").read_text())
    assert group["seeds"] == [3, 5] and group["return_mean_over_seeds"]["n"] == 2
    for seed in (3, 5):
        res = json.loads((out / f"seed_{seed}" / "results.json").read_text())
        assert res["seed"] == seed and res["steps"] == 10 and res["stacked_runs"] == 2
        assert [h["step"] for h in res["history"]] == [5, 10]
        assert isinstance(res["history"][0]["return_mean"], float)
        assert (out / f"seed_{seed}" / "learning_curve.png").stat().st_size > 1000
        assert list((out / f"seed_{seed}" / "logs").rglob("*.csv"))
        exported = load_checkpoint(out / f"seed_{seed}" / "checkpoint.pt")
        # the job's training time goes with each exported run, which a one-seed resume adds to
        assert exported["step"] == 10 and exported["train_time_s"] > 0
    assert "2 seeds: policy return" in proc.stdout
    rows = [r["return_mean"] for r in group["runs"]]
    assert rows[0] != rows[1], "two seeds, two policies"
    # the job resumes from its own checkpoint ...
    run(tmp_path, tiny_experts, "env.seeds=[3,5]", "optim.steps=15", "eval.every=5", f"loss.reward={reward}")
    res = json.loads((out / "seed_5" / "results.json").read_text())
    assert [h["step"] for h in res["history"]] == [5, 10, 15]
    # ... and one seed's directory resumes as a one-seed run
    if reward == "bin":
        from torchrl_vfo.checkpoint import save_checkpoint

        # its summary's wall time adds the exported training time (made an hour here, to show)
        state = load_checkpoint(out / "seed_5" / "checkpoint.pt")
        save_checkpoint(out / "seed_5" / "checkpoint.pt", {**state, "train_time_s": 3600.0})
        run(tmp_path, tiny_experts, "env.seed=5", "optim.steps=20", "eval.every=5", out="out/seed_5")
        res = json.loads((out / "seed_5" / "results.json").read_text())
        assert res["steps"] == 20 and [h["step"] for h in res["history"]] == [5, 10, 15, 20]
        assert 3600 < res["wall_time_s"] < 3600 + 600
        # the stacked job re-run (re-evaluated at its own step 15) keeps that progress aside
        run(tmp_path, tiny_experts, "env.seeds=[3,5]", "optim.steps=15", "eval.every=5")
        kept = list((out / "seed_5").glob("checkpoint.pt.bak-*"))
        assert len(kept) == 1 and load_checkpoint(kept[0])["step"] == 20
        assert load_checkpoint(out / "seed_5" / "checkpoint.pt")["step"] == 15
        assert not list((out / "seed_3").glob("checkpoint.pt.bak-*")), "an unchanged run is rewritten in place"


def test_stacked_bf16_and_one_seed_stacked(tmp_path, tiny_experts):
    run(tmp_path, tiny_experts, "env.seeds=[0]", "precision=bf16", "optim.steps=6", "eval.every=6")
    res = json.loads((tmp_path / "out" / "seed_0" / "results.json").read_text())
    assert res["precision"] == "bf16" and res["steps"] == 6 and res["stacked_runs"] == 1


def test_a_one_seed_run_is_its_seed_of_a_stacked_job(tmp_path, tiny_experts):
    """A one-seed run draws the batches its seed draws in a stacked job, from the same initial
    weights: env.seed=5 and env.seeds=[3,5]'s seed 5 train the same run (to the rounding of the
    stacked engine's batched GEMMs), and env.seeds=[5] exported at step 6 goes on as a one-seed
    run on its own stream (the exported checkpoint holds it) to that same run."""
    from torchrl_vfo.checkpoint import load_checkpoint

    def actor(path):
        state = load_checkpoint(path)["updater"]["actor_loss"]
        return {k: v for k, v in state.items() if k.startswith("actor_network_params")}

    common = ("optim.steps=12", "eval.every=6")
    run(tmp_path, tiny_experts, "env.seed=5", *common, out="single")
    run(tmp_path, tiny_experts, "env.seeds=[3,5]", *common, out="k2")
    run(tmp_path, tiny_experts, "env.seeds=[5]", "optim.steps=6", "eval.every=6", out="half")
    run(tmp_path, tiny_experts, "env.seed=5", *common, out="half/seed_5")
    ref = actor(tmp_path / "single" / "checkpoint.pt")
    for other in ("k2/seed_5", "half/seed_5"):
        torch.testing.assert_close(actor(tmp_path / other / "checkpoint.pt"), ref, atol=1e-6, rtol=1e-5, msg=other)
    seed_3 = actor(tmp_path / "k2" / "seed_3" / "checkpoint.pt")
    assert any(not torch.allclose(seed_3[k], ref[k], atol=1e-4) for k in ref), "another seed, another run"
