"""Hydra launcher running a ``-m`` sweep's jobs as Ray tasks (``hydra/launcher=torchrl_vfo_ray``).

Part of torchrl_vfo; see :mod:`hydra_plugins.torchrl_vfo_ray_launcher.ray_launcher`.
"""
