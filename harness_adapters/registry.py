"""Discoverable harness adapters (entry-point group ``tagavlm.harness_adapters``).

Each adapter package exposes an :class:`AdapterInfo` (``harness_adapters.builtin:ADAPTER``) and is
declared in ``setup.py``; third-party packages can add their own adapters the same way.
:func:`list_adapters` reads the group through ``importlib.metadata`` once the package is
installed and falls back to the adapters shipped here when it is not (a plain checkout).
"""
from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Union

ENTRY_POINT_GROUP = "tagavlm.harness_adapters"
BUILTIN_ADAPTERS = ("harness_adapters.builtin:ADAPTER",)
"""Fallback when the package is not installed (no entry-point metadata)."""


@dataclass(frozen=True)
class AdapterInfo:
    """What a harness adapter is and how to get an agent for it."""

    name: str
    description: str
    agent_factory: Union[str, Callable[..., Any]]
    """``"module:function"`` (imported on demand, so listing adapters stays cheap) or a callable."""

    def load_factory(self) -> Callable[..., Any]:
        if callable(self.agent_factory):
            return self.agent_factory
        module_name, _, attr = self.agent_factory.partition(":")
        if not attr:
            raise ValueError(
                f"adapter {self.name}: agent_factory {self.agent_factory!r} must look like 'module:function'"
            )
        return getattr(importlib.import_module(module_name), attr)


def _load(spec: str) -> AdapterInfo:
    module_name, _, attr = spec.partition(":")
    info = getattr(importlib.import_module(module_name), attr)
    if not isinstance(info, AdapterInfo):
        raise TypeError(f"{spec} is a {type(info).__name__}, not an AdapterInfo")
    return info


def list_adapters() -> list[AdapterInfo]:
    """All adapters, sorted by name (entry points when installed, else the shipped ones)."""
    from importlib.metadata import entry_points

    found: dict[str, AdapterInfo] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        info = ep.load()
        if not isinstance(info, AdapterInfo):
            raise TypeError(f"entry point {ep.name} = {ep.value} is a {type(info).__name__}, not an AdapterInfo")
        found[info.name] = info
    if not found:
        for spec in BUILTIN_ADAPTERS:
            info = _load(spec)
            found[info.name] = info
    return [found[name] for name in sorted(found)]
