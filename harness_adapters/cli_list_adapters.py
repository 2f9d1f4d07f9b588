"""The ``tagavlm list-adapters`` subcommand: the harness adapters installed in this environment.

    tagavlm list-adapters

Adapters are found through the ``tagavlm.harness_adapters`` entry-point group (``setup.py``), so a
third-party package can add its own next to ``builtin``, ``duet`` and ``mapgpt``. Each entry point
names an object with ``name`` / ``description`` / ``entry`` attributes (``registry.AdapterInfo``);
one that fails to load is listed with its error rather than hiding the others.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from importlib import metadata

ENTRY_POINT_GROUP = "tagavlm.harness_adapters"
"""Entry-point group every harness adapter registers under."""


@dataclass(frozen=True)
class AdapterListing:
    """One line of ``tagavlm list-adapters``: what the entry point says, or why it failed to load."""

    name: str
    target: str
    description: str
    error: str | None = None


def discover_adapters() -> list[AdapterListing]:
    """Load every entry point of :data:`ENTRY_POINT_GROUP`, sorted by name."""
    listings = []
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            info = ep.load()
        except Exception as exc:  # an adapter with a missing optional dependency must not hide the rest
            listings.append(AdapterListing(ep.name, ep.value, "", f"{type(exc).__name__}: {exc}"))
            continue
        description = getattr(info, "description", None) or (getattr(info, "__doc__", None) or "").strip()
        target = getattr(info, "entry", None) or ep.value
        listings.append(AdapterListing(str(getattr(info, "name", None) or ep.name), str(target),
                                       str(description).splitlines()[0] if description else ""))
    return sorted(listings, key=lambda item: item.name)


def format_listing(listings: list[AdapterListing]) -> str:
    """The table printed by the command (name, entry, description or load error)."""
    if not listings:
        return (f"no adapters registered in entry-point group {ENTRY_POINT_GROUP!r}; "
                "install the package (pip install -e .) so its entry points exist")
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
