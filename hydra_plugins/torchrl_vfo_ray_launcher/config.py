"""The ``hydra/launcher=torchrl_vfo_ray`` config group entry (registered when Hydra scans its plugins;
no ``from __future__ import annotations`` here: Hydra runs this module before it is in ``sys.modules``)."""
from dataclasses import dataclass, field

from hydra.core.config_store import ConfigStore


@dataclass
class TorchRLVfORayLauncherConf:
    _target_: str = "hydra_plugins.torchrl_vfo_ray_launcher.ray_launcher.RayLauncher"
    # a running cluster ("auto", "ray://host:10001", "host:6379"); null: a new local instance of
    # num_cpus CPUs (never a cluster found through RAY_ADDRESS); a Ray this process already
    # initialised is used as it is (with a warning naming the settings it ignores)
    address: str | None = None
    num_cpus: int | None = None
    # Ray resources of one job: how many jobs run at once on a node (the recipes train at
    # `threads` torch threads; Ray sets OMP_NUM_THREADS to this number in its workers)
    cpus_per_job: float = 1.0
    # every job runs in a fresh worker process (Ray's max_calls=1), as submitit's jobs do: nothing
    # of one job (memory the allocator keeps, threads, open simulations) reaches the next;
    # max_retries: retries of a job whose worker or node died (a killed job resumes from its checkpoint when
    # its results directory is on storage the retry sees); a job that raises is not retried
    max_retries: int = 0
    # variables of the launching shell given to every job (those set), beside env_vars; Ray sets
    # them in place of a node's own values (so PYTHONPATH, a node-specific path, is not forwarded)
    forward_env: list[str] = field(default_factory=lambda: ["MUJOCO_GL", "TORCHRL_VFO_DATA"])
    env_vars: dict[str, str] = field(default_factory=dict)
    # the jobs' output (progress bars included) printed by the launching process
    log_to_driver: bool = True


ConfigStore.instance().store(group="hydra/launcher", name="torchrl_vfo_ray", node=TorchRLVfORayLauncherConf,
                             provider="torchrl_vfo")
