"""The README's composition example runs as written (on tiny data, a few steps)."""
from __future__ import annotations

import re
from pathlib import Path

from conftest import make_transitions

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_composition_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    code = next(b for b in blocks if "MixtureReplayBuffer(" in b)
    code = code.replace("range(100_000)", "range(3)")
    expert = make_transitions(40, obs_dim=17, act_dim=None, reward=False)
    background = make_transitions(40, obs_dim=17, act_dim=6)
    namespace = {"expert": expert, "background": background}
    exec(compile(code, str(README), "exec"), namespace)
    assert namespace["target_updater"].counter == 3
