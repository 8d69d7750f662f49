"""hydra/launcher=torchrl_vfo_ray: a -m sweep's jobs as Ray tasks on a local Ray instance."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from torchrl_vfo.evaluation.results import read_runs

pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[ray]')")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).parent))
from test_benchmark_recipe import data_root, tiny_run  # noqa: E402,F401  (the module's fixture)

APP = textwrap.dedent("""
    import os
    from pathlib import Path

    import hydra
    from omegaconf import DictConfig

    from torchrl_vfo._hydra_fixes import expose_editable_plugins

    from hydra.experimental.callback import Callback


    class Record(Callback):  # appends each job's end (its x and status) to path

        def __init__(self, path):
            self.path = path

        def on_job_end(self, config, job_return, **kwargs):
            with open(self.path, "a") as f:
                # what run_job's result carries: the job's number, output dir, and task config
                num, out = config.hydra.job.num, config.hydra.runtime.output_dir
                f.write(f"{config.x}:{job_return.status.name}:{num}:{Path(out).name}:{'hydra' in job_return.cfg}\\n")


    @hydra.main(version_base=None, config_path=None, config_name=None)
    def main(cfg: DictConfig) -> int:
        if cfg.x == 2:
            raise ValueError("job x=2 refuses")
        if cfg.x == 4:
            os._exit(3)  # the worker dies: no exception, no on_job_end of its own
        out = Path("written")  # relative: the launching directory
        out.mkdir(exist_ok=True)
        (out / f"x{cfg.x}.txt").write_text(os.environ.get("VFO_RAY_TEST", "unset"))
        return cfg.x

    if __name__ == "__main__":
        expose_editable_plugins()
        main()
""")


def launch(tmp_path, *overrides, xs="1,2,3"):
    (tmp_path / "app.py").write_text(APP)
    cmd = [sys.executable, "app.py", "-m", f"+x={xs}", "hydra/launcher=torchrl_vfo_ray",
           "hydra.launcher.num_cpus=2", "hydra.launcher.cpus_per_job=0.5", f"hydra.sweep.dir={tmp_path / 'sweep'}",
           *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)


def test_jobs_run_in_the_launching_directory_and_failures_leave_the_others(tmp_path):
    """x=2 raises, x=4's worker dies: x=1 and x=3 still run, in the launching directory with
    the forwarded variable, and hydra.callbacks see every job's end, the lost one's too."""
    ends = tmp_path / "ends.txt"
    out = launch(tmp_path, "+hydra.launcher.env_vars.VFO_RAY_TEST=forwarded",
                 "+hydra.callbacks.record._target_=__main__.Record", f"+hydra.callbacks.record.path={ends}",
                 xs="1,2,3,4")
    # the sweep fails with the first failed job's own error, once every job has run
    assert out.returncode != 0 and "job x=2 refuses" in out.stderr
    assert sorted(p.name for p in (tmp_path / "written").iterdir()) == ["x1.txt", "x3.txt"]
    assert (tmp_path / "written" / "x3.txt").read_text() == "forwarded"
    # job number, output directory name, and a task config without its hydra node, as run_job gives
    assert sorted(ends.read_text().split()) == [
        "1:COMPLETED:0:0:False", "2:FAILED:1:1:False", "3:COMPLETED:2:2:False", "4:FAILED:3:3:False"]


@pytest.mark.parametrize("override, message", [
    ("hydra.launcher.cpus_per_job=0", "hydra.launcher.cpus_per_job=0.0: must be > 0"),
    ("hydra.launcher.max_retries=-1", "hydra.launcher.max_retries=-1: must be >= 0"),
    # more than any node has: Ray itself would only warn and wait for ever
    ("hydra.launcher.cpus_per_job=3", "no node of this Ray cluster has that many CPUs (the largest has 2)"),
])
def test_bad_launcher_settings_are_named(tmp_path, override, message):
    out = launch(tmp_path, override)
    assert out.returncode != 0 and message in out.stderr
    assert not (tmp_path / "written").exists()


def test_benchmark_grid_on_ray(tmp_path, data_root):  # noqa: F811
    results = tmp_path / "results"
    out = tiny_run(data_root, results, "hydra/launcher=torchrl_vfo_ray", "hydra.launcher.num_cpus=2",
                   "algorithm=bc,bco", "level=1,2")
    assert out.returncode == 0, out.stderr[-4000:]
    rows = read_runs(results / "runs.csv")
    assert sorted((r["algorithm"], r["level"]) for r in rows) == [("bc", 1.0), ("bc", 2.0), ("bco", 1.0), ("bco", 2.0)]
    again = tiny_run(data_root, results, "hydra/launcher=torchrl_vfo_ray", "hydra.launcher.num_cpus=2",
                     "algorithm=bc,bco", "level=1,2")
    assert again.returncode == 0 and len(read_runs(results / "runs.csv")) == 4
