"""torchrl_vfo/_hydra_fixes.py: Hydra's plugin scan and an editable install's namespace portion."""
from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

SCAN = """
import sys
if sys.argv[1] == "fix":
    from torchrl_vfo._hydra_fixes import expose_editable_plugins
    print("added:", expose_editable_plugins())
from hydra.core.plugins import Plugins
from hydra.plugins.launcher import Launcher
print("launchers:", sorted(p.__name__ for p in Plugins.instance().discover(Launcher)))
"""


def _editable() -> bool:
    spec = importlib.util.find_spec("hydra_plugins.torchrl_vfo_ray_launcher")
    return spec is not None and "site-packages" not in str(spec.origin)


@pytest.mark.skipif(not _editable(), reason="the plugin is installed as a regular package: Hydra sees it unaided")
def test_hydra_misses_the_editable_plugin_and_the_fix_exposes_it(tmp_path):
    def scan(mode):
        out = subprocess.run([sys.executable, "-c", SCAN, mode], capture_output=True, text=True, timeout=120,
                             cwd=tmp_path)  # outside the repository: its root is not on sys.path
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout

    assert "RayLauncher" not in scan("plain")  # the bug: pkgutil cannot list the editable portion
    fixed = scan("fix")
    assert "added: True" in fixed and "RayLauncher" in fixed


def test_the_fix_does_nothing_where_hydra_already_sees_the_plugin():
    from torchrl_vfo._hydra_fixes import expose_editable_plugins

    expose_editable_plugins()
    assert expose_editable_plugins() is False  # idempotent: the directory is not added twice
    import pkgutil

    import hydra_plugins

    names = [m.name for m in pkgutil.iter_modules(hydra_plugins.__path__)]
    assert names.count("torchrl_vfo_ray_launcher") == 1
