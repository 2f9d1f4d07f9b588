"""Helpers shared by the subcommand modules of ``harness_adapters.cli`` (no subcommand lives here)."""
from __future__ import annotations

import json
from pathlib import Path

from tagavlm_plugin.config_utils import ConfigError
from tagavlm_plugin.errors import raised_deliberately


def missing_field(exc: KeyError, path: Path) -> Exception:
    """A record of a results file without a field the command needs (``record["path"]``); a KeyError
    raised on purpose (its message names the episode) is passed on as it is."""
    if raised_deliberately(exc):
        return exc
    return ConfigError(f"{path}: a record has no field {exc.args[0]!r}" if exc.args else f"{path}: {exc}")


def write_json_report(path: Path, payload: object) -> None:
    """Write a command's report as indented JSON (parent folders created) and say where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {path}")
