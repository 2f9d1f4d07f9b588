"""``tagavlm list-adapters``: entry-point discovery, listing format, broken adapters reported."""
from __future__ import annotations

import argparse
from importlib import metadata

from harness_adapters.cli import list_adapters as cli

GROUP = cli.ENTRY_POINT_GROUP


def _fake_entry_points(monkeypatch, *eps: metadata.EntryPoint) -> None:
    real = metadata.entry_points

    def entry_points(group=None, **kwargs):
        # other groups (networkx reads its backends on import) keep the real answer
        return list(eps) if group == GROUP else real(group=group, **kwargs)

    monkeypatch.setattr(cli.metadata, "entry_points", entry_points)


def test_lists_loaded_adapters_and_reports_broken_ones(monkeypatch, capsys):
    _fake_entry_points(
        monkeypatch,
        metadata.EntryPoint("zeta", "harness_adapters.duet:ADAPTER", GROUP),
        metadata.EntryPoint("broken", "no_such_module_for_tagavlm:ADAPTER", GROUP),
        metadata.EntryPoint("wrong_type", "harness_adapters.cli.list_adapters:AdapterListing", GROUP),
    )
    listings = cli.discover_adapters()
    assert [item.name for item in listings] == ["broken", "duet", "wrong_type"]
    assert listings[0].error and "no_such_module_for_tagavlm" in listings[0].error
    assert listings[1].error is None and listings[1].target == "harness_adapters.duet:TagaVLMDuetAgent"
    assert "not an AdapterInfo" in listings[2].error

    parser = argparse.ArgumentParser()
    cli.add_list_adapters_command(parser.add_subparsers())
    args = parser.parse_args(["list-adapters"])
    assert args.func(args) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("broken") and "failed to load" in out[0]
    assert out[1].startswith("duet ") and "DUET drop-in" in out[1]


def test_plain_checkout_lists_the_shipped_adapters(monkeypatch):
    _fake_entry_points(monkeypatch)
    listings = cli.discover_adapters()
    assert {"builtin", "duet", "mapgpt"} <= {item.name for item in listings}
    assert not [item for item in listings if item.error]
    from harness_adapters.duet import TagaVLMDuetAgent
    from harness_adapters.mapgpt import TagaVLMMapGPTAgent
    from harness_adapters.registry import AdapterInfo

    factories = {item.name: item.target for item in listings}
    assert AdapterInfo("x", "", factories["duet"]).load_factory() is TagaVLMDuetAgent
    assert AdapterInfo("x", "", factories["mapgpt"]).load_factory() is TagaVLMMapGPTAgent


def test_every_entry_point_declared_in_setup_py_resolves_to_an_adapter():
    import ast
    import importlib
    from pathlib import Path

    from harness_adapters.registry import AdapterInfo

    tree = ast.parse((Path(__file__).resolve().parents[2] / "setup.py").read_text())
    declared = None
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == GROUP:
                    declared = ast.literal_eval(value)
    assert declared, f"setup.py declares no {GROUP} entry points"
    names = set()
    for line in declared:
        name, _, target = (part.strip() for part in line.partition("="))
        module_name, _, attr = target.partition(":")
        info = getattr(importlib.import_module(module_name), attr)
        assert isinstance(info, AdapterInfo) and info.name == name, line
        info.load_factory()
        names.add(name)
    assert {"builtin", "duet", "mapgpt"} <= names
