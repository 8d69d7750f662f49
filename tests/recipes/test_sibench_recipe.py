"""End-to-end smoke test of recipes/sibench.py on tiny settings, and its config errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "sibench.py"
TINY = ["task=Hopper-v5", "demos.episodes=3", "ladder.levels=[1,3]", "ladder.episodes=2",
        "ladder.bc_steps=3", "ladder.num_cells=[8]", "bimodal.episodes=2", "bimodal.points=3",
        "num_envs=2", "chunk_episodes=1"]


def run(tmp_path, experts, *overrides):
    cmd = [sys.executable, str(RECIPE), f"root={tmp_path / 'data'}", f"expert_dir={experts}",
           f"hydra.run.dir={tmp_path / 'hydra'}", *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)


def test_builds_ladder_and_bimodal_and_is_idempotent(tmp_path, tiny_experts):
    out = run(tmp_path, tiny_experts, *TINY)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "## Hopper-v5 ladder, seed 0" in out.stdout and "## Hopper-v5 bimodal sweep" in out.stdout
    table = out.stdout.split("## Hopper-v5 ladder, seed 0")[1]
    assert "| 1 | 2 |" in table and "| 3 | 2 |" in table
    data = tmp_path / "data"
    assert (data / "sibench_returns.png").stat().st_size > 0
    assert (data / "sibench_returns_bimodal.png").stat().st_size > 0
    assert (data / "Hopper-v5" / "ladder_s0.json").exists()
    stamp = (data / "Hopper-v5" / "background_bc3_discrete_n2_s0" / "card.json").stat().st_mtime_ns
    again = run(tmp_path, tiny_experts, *TINY)
    assert again.returncode == 0, again.stderr[-3000:]
    assert (data / "Hopper-v5" / "background_bc3_discrete_n2_s0" / "card.json").stat().st_mtime_ns == stamp


def test_bad_config_fails_before_building(tmp_path, tiny_experts):
    out = run(tmp_path, tiny_experts, *TINY, "task=Pong-v5")
    assert out.returncode != 0 and "task='Pong-v5': expected a known task" in out.stderr
    out = run(tmp_path, tiny_experts, *TINY, "ladder.levels=[1,5]")
    assert out.returncode != 0 and "ladder.levels=[1, 5]: levels [5] exceed demos.episodes=3" in out.stderr
    assert not (tmp_path / "data").exists()


def test_an_external_expert_set_gives_the_demos_and_the_bimodal_expert_half(tmp_path, tiny_experts):
    """demos.source: the first demos.episodes episodes are the demonstrations, the next
    bimodal.episodes the mixtures' expert half (not the shipped expert's rollouts)."""
    from torchrl_vfo.data.interop import episode_returns
    from torchrl_vfo.data.rollout import rollout_episodes
    from torchrl_vfo.data.store import load_dataset, save_dataset

    external, _ = rollout_episodes("Hopper-v5", None, 5, num_envs=2, seed=11)  # stands in for a D4RL expert set
    returns = episode_returns(external)
    source = f"dataset:{save_dataset(external, tmp_path / 'external', {'source_policy': 'test'})}"
    overrides = [*TINY, f"demos.source={source}", "ladder.levels=[1]", "bimodal.points=2"]
    out = run(tmp_path, tiny_experts, *overrides)
    assert out.returncode == 0, out.stderr[-3000:]
    data = tmp_path / "data" / "Hopper-v5"
    _, point = load_dataset(data / "bimodal_e100_n2_s0", check_values=False)
    assert point["expert_exploration"] == "dataset" and point["expert_episodes"] == 2
    assert point["episode_returns"] == returns[3:5]  # the source's episodes 3 and 4
    assert point["source_rollouts"]["expert"]["source_policy"].endswith("(episodes 3-4)")
    _, demos = load_dataset(next((tmp_path / "data" / "imported").glob("*_demos_n3")) / "observations",
                            check_values=False)
    assert demos["episode_returns"] == returns[:3]
    # the benchmark reads these cells with datasets.demos_source; without it, the shipped expert's
    # demos (built here for another rung) do not match the rung's BC nor the point's expert half
    from torchrl_vfo.data.sibench import cell_datasets

    kw = {"demos_episodes": 3, "ladder_episodes": 2, "bimodal_episodes": 2}
    for data_kind, level in (("sibench", 1), ("bimodal", 1.0)):
        assert cell_datasets(tmp_path / "data", "Hopper-v5", data_kind, level, demos_source=source, **kw)
    shipped = run(tmp_path, tiny_experts, *TINY, "ladder.levels=[3]", "bimodal.enabled=false")
    assert shipped.returncode == 0, shipped.stderr[-3000:]
    with pytest.raises(ValueError, match="was trained on other demonstrations"):
        cell_datasets(tmp_path / "data", "Hopper-v5", "sibench", 1, **kw)
    with pytest.raises(ValueError, match=r"expert half is .*\(episodes 3-4\)"):
        cell_datasets(tmp_path / "data", "Hopper-v5", "bimodal", 1.0, **kw)
    assert cell_datasets(tmp_path / "data", "Hopper-v5", "sibench", 3, **kw)  # the shipped expert's own rung
    too_few = run(tmp_path, tiny_experts, *overrides, "bimodal.episodes=3", "bimodal.seed=1")
    assert too_few.returncode != 0
    assert "holds 5 episodes: 3 more after its first 3 (the demonstrations) are needed" in too_few.stderr
    assert "Lower bimodal.episodes or demos.episodes, or set bimodal.enabled=false" in too_few.stderr
