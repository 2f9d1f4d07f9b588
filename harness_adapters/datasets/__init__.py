"""Benchmarks on the Matterport3D graphs as registered modules: ``r2r`` (default), ``r4r``, ``reverie``.

``get_dataset(name)`` gives the :class:`~.base.Dataset` registered as ``name``; see :mod:`.base` for
what a dataset module provides and how to add one (a module that calls ``register_dataset``, imported
here).
"""
from __future__ import annotations

from tagavlm_plugin.config_utils import ConfigError

from . import r2r, r4r, reverie  # noqa: F401  (each registers itself)
from .base import DEFAULT_DATASET, Dataset, register_dataset, registered


def available_datasets() -> list[str]:
    return sorted(registered())


def get_dataset(name: str | None, field: str = "dataset") -> Dataset:
    """The registered dataset ``name`` (``None``: R2R); an unknown name is a ConfigError naming ``field``."""
    datasets = registered()
    name = DEFAULT_DATASET if name is None else name
    if not isinstance(name, str) or name not in datasets:
        raise ConfigError(f"{field}: unknown dataset {name!r} (available: {', '.join(sorted(datasets))})")
    return datasets[name]


__all__ = ["DEFAULT_DATASET", "Dataset", "available_datasets", "get_dataset", "register_dataset"]
