"""The ``tagavlm list-adapters`` subcommand: the harness adapters installed in this environment.

    tagavlm list-adapters

Adapters are found through the ``tagavlm.harness_adapters`` entry-point group (``setup.py``), so a
third-party package can add its own next to ``builtin``, ``duet`` and ``mapgpt``. Each entry point
names a :class:`~harness_adapters.registry.AdapterInfo`. In a checkout that is not pip-installed
(no entry-point metadata) the adapters shipped here are listed. Unlike
:func:`harness_adapters.registry.list_adapters`, one that fails to load is listed with its error
rather than hiding the others, which is what a user debugging an installation needs.
"""
from __future__ import annotations

import argparse
import importlib
from dataclasses import dataclass
from importlib import metadata

from harness_adapters.registry import BUILTIN_ADAPTERS, ENTRY_POINT_GROUP, AdapterInfo

SHIPPED_ADAPTERS = tuple(dict.fromkeys(
    BUILTIN_ADAPTERS + ("harness_adapters.duet:ADAPTER", "harness_adapters.mapgpt:ADAPTER")))
"""Listed when the group is empty (a plain checkout): every adapter this package declares."""


@dataclass(frozen=True)
class AdapterListing:
    """One line of ``tagavlm list-adapters``: what the entry point says, or why it failed to load."""

    name: str
    target: str
    """The agent factory (``module:attribute``), or the entry point's value when it failed to load."""
    description: str
    error: str | None = None


def discover_adapters() -> list[AdapterListing]:
    """Load every adapter of :data:`ENTRY_POINT_GROUP` (or the shipped ones), sorted by name."""
    specs = [(ep.name, ep.value, ep.load) for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)]
    if not specs:
        specs = [(spec.rpartition(":")[0].rpartition(".")[2], spec, _importer(spec)) for spec in SHIPPED_ADAPTERS]
    listings = []
    for name, target, load in specs:
        try:
            info = load()
            if not isinstance(info, AdapterInfo):
                raise TypeError(f"{target} is a {type(info).__name__}, not an AdapterInfo")
        except Exception as exc:  # an adapter with a missing optional dependency must not hide the rest
            listings.append(AdapterListing(name, target, "", f"{type(exc).__name__}: {exc}"))
            continue
        factory = info.agent_factory if isinstance(info.agent_factory, str) else \
            f"{info.agent_factory.__module__}:{info.agent_factory.__qualname__}"
        listings.append(AdapterListing(info.name, factory, info.description))
    return sorted(listings, key=lambda item: item.name)


def _importer(spec: str):
    def load() -> object:
        module_name, _, attr = spec.partition(":")
        return getattr(importlib.import_module(module_name), attr)

    return load


def format_listing(listings: list[AdapterListing]) -> str:
    """The table printed by the command (name, entry, description or load error)."""
    if not listings:
        return f"no adapters registered in entry-point group {ENTRY_POINT_GROUP!r}"
    width = max(len(item.name) for item in listings)
    target_width = max(len(item.target) for item in listings)
    lines = []
    for item in listings:
        text = f"failed to load: {item.error}" if item.error else item.description
        lines.append(f"{item.name:<{width}}  {item.target:<{target_width}}  {text}".rstrip())
    return "\n".join(lines)


def run_list_adapters(args: argparse.Namespace) -> int:
    """Print the adapters; exit code 1 when one fails to load, so CI notices a broken entry point."""
    listings = discover_adapters()
    print(format_listing(listings))
    return 1 if any(item.error for item in listings) else 0


def add_list_adapters_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm list-adapters``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "list-adapters",
        help="list the harness adapters (entry-point group tagavlm.harness_adapters)",
        description=f"List the harness adapters registered in the {ENTRY_POINT_GROUP!r} entry-point group.",
    )
    parser.set_defaults(func=run_list_adapters)
    return parser
