"""tests/conftest.py: with TORCHRL_VFO_REQUIRE_EXTRAS=1 (.ci/run) a skip for a missing extra fails."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = '''
import pytest

def test_missing_module():
    pytest.importorskip("torchrl_vfo_no_such_module")

@pytest.mark.skipif(True, reason="robosuite is not installed (pip install robosuite==1.5.1)")
def test_missing_marker():
    pass

def test_other_skip():
    pytest.skip("offscreen rendering is unavailable")
'''


@pytest.mark.parametrize("require", [False, True])
def test_skips_for_missing_extras_fail_only_when_required(tmp_path, require):
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "test_skips.py").write_text(TESTS)
    env = {k: v for k, v in os.environ.items() if k != "TORCHRL_VFO_REQUIRE_EXTRAS"}
    if require:
        env["TORCHRL_VFO_REQUIRE_EXTRAS"] = "1"
    run = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-o", "addopts=",
                          "-rA", "--rootdir", str(tmp_path), str(tmp_path)],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    if require:
        assert run.returncode == 1, run.stdout[-2000:]
        # the importorskip fails in the call, the skipif mark in the setup (an error)
        assert "1 failed, 1 skipped, 1 error" in run.stdout, run.stdout[-2000:]
        assert "skipped: could not import 'torchrl_vfo_no_such_module'" in run.stdout
        assert "skipped: robosuite is not installed" in run.stdout
    else:
        assert run.returncode == 0 and "3 skipped" in run.stdout, run.stdout[-2000:]
