"""Hydra and setuptools: the one place this project works around their interplay.

``expose_editable_plugins``: Hydra finds its plugins by walking the ``hydra_plugins``
namespace package with :func:`pkgutil.walk_packages`. An editable install
(``pip install -e .``, setuptools >= 64) provides this project's portion of that namespace,
``hydra_plugins.torchrl_vfo_ray_launcher`` (the ``hydra/launcher=torchrl_vfo_ray`` launcher),
through an import hook that ``pkgutil`` cannot list, so Hydra never sees the launcher unless
the repository root happens to be the working directory. The recipes call this before Hydra
starts; it adds the portion's real directory to ``hydra_plugins.__path__`` and has Hydra scan its
plugins at once (the namespace path is recomputed, without the added entry, whenever
``sys.path`` changes; Hydra scans once per process and keeps what it found). A regular
(non-editable) install puts the package under ``site-packages/hydra_plugins`` and needs none of
it. Tested by ``tests/recipes/test_ray_launcher.py`` (its app runs outside the repository).
"""
from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

PLUGIN = "hydra_plugins.torchrl_vfo_ray_launcher"


def expose_editable_plugins() -> bool:
    """Makes this project's Hydra plugin visible to Hydra's plugin scan; ``True`` when a
    directory had to be added (an editable install), ``False`` when Hydra already saw it or
    the plugin is not installed.

    Examples:
        >>> from torchrl_vfo._hydra_fixes import expose_editable_plugins
        >>> _ = expose_editable_plugins()
        >>> import hydra_plugins, pkgutil
        >>> "torchrl_vfo_ray_launcher" in {m.name for m in pkgutil.iter_modules(hydra_plugins.__path__)}
        True
    """
    try:
        spec = importlib.util.find_spec(PLUGIN)
    except ImportError:
        return False
    if spec is None or not spec.submodule_search_locations:
        return False
    namespace = importlib.import_module("hydra_plugins")
    portion = str(Path(next(iter(spec.submodule_search_locations))).parent)
    if any(Path(p) == Path(portion) for p in namespace.__path__ if not p.startswith("__editable__")):
        return False
    namespace.__path__.append(portion)
    from hydra.core.plugins import Plugins

    Plugins.instance()  # the scan, now, while the entry is there
    return True
