"""A Hydra launcher that runs each job of a ``-m`` sweep as one Ray task.

``python recipes/benchmark.py -m hydra/launcher=torchrl_vfo_ray hydra.launcher.address=auto ...``
runs the sweep's jobs on a Ray cluster (``address=null``: a new local instance of
``hydra.launcher.num_cpus`` CPUs), ``hydra.launcher.cpus_per_job`` CPUs each, every job in a
fresh worker process. Every job runs in
the launching directory (the recipes' relative paths, ``results/<name>``, mean the same thing
there), so on a cluster that directory must be on storage every node sees; a job whose worker
dies is retried ``max_retries`` times, and the recipes' jobs resume from their checkpoints. A
failed job does not stop the others: the launcher waits for all of them, then Hydra raises the
first failure; ``hydra.callbacks``' ``on_job_end`` sees every job, a lost one's called here. Ray is imported when the first sweep launches (the ``ray`` extra), not when
Hydra scans its plugins.
"""
from __future__ import annotations

import copy
import logging
import os
from collections.abc import Sequence
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.core.singleton import Singleton
from hydra.core.utils import (
    JobReturn,
    JobStatus,
    configure_log,
    filter_overrides,
    run_job,
    setup_globals,
)
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, open_dict, read_write

log = logging.getLogger(__name__)


def _job_config(idx: int, overrides: Sequence[str], hydra_context: HydraContext, config: DictConfig) -> DictConfig:
    """Job ``idx``'s composed sweep config, with its id and number, set as Hydra's config."""
    sweep_config = hydra_context.config_loader.load_sweep_config(config, list(overrides))
    with open_dict(sweep_config):
        sweep_config.hydra.job.id = f"{sweep_config.hydra.job.name}_{idx}"
        sweep_config.hydra.job.num = idx
    HydraConfig.instance().set_config(sweep_config)
    return sweep_config


def _execute_job(idx: int, overrides: Sequence[str], hydra_context: HydraContext, config: DictConfig,
                 task_function: TaskFunction, singleton_state: dict, cwd: str) -> JobReturn:
    """One job in a Ray worker: Hydra's globals and singletons restored, the sweep config of
    ``overrides`` composed, the task run in the launching directory ``cwd``."""
    if not Path(cwd).is_dir():
        raise FileNotFoundError(f"the launching directory {cwd} does not exist on this Ray node: "
                                "a cluster's jobs need it on storage every node sees")
    os.chdir(cwd)
    setup_globals()
    Singleton.set_state(singleton_state)
    sweep_config = _job_config(idx, overrides, hydra_context, config)
    return run_job(hydra_context=hydra_context, config=sweep_config, task_function=task_function,
                   job_dir_key="hydra.sweep.dir", job_subdir_key="hydra.sweep.subdir")


class RayLauncher(Launcher):
    """Runs each job of a sweep as a Ray task (see the module docstring and ``config.py``)."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None, cpus_per_job: float = 1.0,
                 max_retries: int = 0, forward_env: Sequence[str] = (), env_vars: dict | None = None,
                 log_to_driver: bool = True) -> None:
        if cpus_per_job <= 0:
            raise ValueError(f"hydra.launcher.cpus_per_job={cpus_per_job}: must be > 0")
        if max_retries < 0:
            raise ValueError(f"hydra.launcher.max_retries={max_retries}: must be >= 0")
        if num_cpus is not None and num_cpus < 1:
            raise ValueError(f"hydra.launcher.num_cpus={num_cpus}: must be >= 1 (or null: all of this machine's)")
        self.address, self.num_cpus, self.cpus_per_job = address, num_cpus, cpus_per_job
        self.max_retries, self.log_to_driver = max_retries, log_to_driver
        self.forward_env, self.env_vars = list(forward_env), dict(env_vars or {})
        self.config: DictConfig | None = None
        self.task_function: TaskFunction | None = None
        self.hydra_context: HydraContext | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.config, self.task_function, self.hydra_context = config, task_function, hydra_context

    def job_env(self) -> dict[str, str]:
        """The environment variables every job gets: ``forward_env``'s that are set here, then ``env_vars``."""
        env = {name: os.environ[name] for name in self.forward_env if name in os.environ}
        return {**env, **{str(k): str(v) for k, v in self.env_vars.items()}}

    def _init_ray(self):
        try:
            import ray
        except ImportError as err:
            raise ImportError("hydra/launcher=torchrl_vfo_ray needs Ray: pip install -e '.[ray]'") from err
        if ray.is_initialized():
            log.warning("Ray is already initialised in this process: the sweep runs on it as it is "
                        "(hydra.launcher.address, num_cpus and log_to_driver are not applied)")
        else:
            # address=None would let Ray join whatever cluster RAY_ADDRESS or /tmp/ray names
            kwargs = {"address": self.address} if self.address else {"address": "local", "num_cpus": self.num_cpus}
            ray.init(include_dashboard=False, log_to_driver=self.log_to_driver, **kwargs)
        largest = max((float(n.get("Resources", {}).get("CPU", 0.0)) for n in ray.nodes() if n.get("Alive")),
                      default=0.0)
        if self.cpus_per_job > largest:  # Ray would only warn that the task is infeasible, and wait forever
            raise ValueError(f"hydra.launcher.cpus_per_job={self.cpus_per_job}: no node of this Ray cluster has "
                             f"that many CPUs (the largest has {largest:g})")
        return ray

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        setup_globals()
        assert self.config is not None and self.task_function is not None and self.hydra_context is not None
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        ray = self._init_ray()
        log.info(f"Ray ({ray.get_runtime_context().gcs_address}) is launching {len(job_overrides)} jobs, "
                 f"{self.cpus_per_job} CPU(s) each; sweep output dir: {sweep_dir}")
        remote = ray.remote(num_cpus=self.cpus_per_job, max_retries=self.max_retries, max_calls=1,
                            runtime_env={"env_vars": self.job_env()})(_execute_job)
        # what every job shares, put in the object store once
        shared = [ray.put(x) for x in (self.hydra_context, self.config, self.task_function, Singleton.get_state())]
        cwd = os.getcwd()
        futures = []
        for i, overrides in enumerate(job_overrides):
            idx = initial_job_idx + i
            log.info(f"\t#{idx} : {' '.join(filter_overrides(overrides))}")
            futures.append(remote.remote(idx, list(overrides), *shared, cwd))
        results = []
        for i, (overrides, future) in enumerate(zip(job_overrides, futures)):
            try:  # each job's own outcome: one that failed does not hide the others'
                results.append(ray.get(future))
            except Exception as err:  # a worker or node that died past its retries, or a lost task
                results.append(self._lost_job(initial_job_idx + i, overrides, err))
        return results

    def _lost_job(self, idx: int, overrides: Sequence[str], err: Exception) -> JobReturn:
        """The failed result of job ``idx`` whose worker died, shaped as ``run_job``'s (its task
        config, its Hydra config), and the ``on_job_end`` that its worker could not call, so that
        ``hydra.callbacks`` see every job end. (A result lost after its worker had called
        ``on_job_end``, in transfer, is reported a second time, as failed.)"""
        ret = JobReturn(overrides=list(overrides), status=JobStatus.FAILED)
        ret.return_value = err
        try:
            config = _job_config(idx, overrides, self.hydra_context, self.config)
            with read_write(config.hydra.runtime), open_dict(config.hydra.runtime):
                config.hydra.runtime.output_dir = os.path.abspath(os.path.join(
                    str(config.hydra.sweep.dir), str(config.hydra.sweep.subdir)))
            HydraConfig.instance().set_config(config)
            ret.hydra_cfg = copy.deepcopy(HydraConfig.instance().cfg)
            ret.cfg = copy.deepcopy(config)
            with read_write(ret.cfg), open_dict(ret.cfg):
                del ret.cfg["hydra"]
        except Exception as compose_err:  # the job's error stays the one Hydra raises
            log.warning(f"the config of the lost job {' '.join(overrides)} could not be composed: {compose_err}")
            return ret
        self.hydra_context.callbacks.on_job_end(config=config, job_return=ret)
        return ret


__all__ = ["RayLauncher"]
