"""Adapter discovery: the entry-point group, with the shipped fallback for an uninstalled checkout."""
from __future__ import annotations

import pytest

from harness_adapters import registry
from harness_adapters.builtin import ADAPTER
from harness_adapters.registry import AdapterInfo, list_adapters


def test_builtin_adapter_is_listed_and_its_factory_loads():
    names = [a.name for a in list_adapters()]
    assert "builtin" in names
    assert ADAPTER.name == "builtin"
    from harness_adapters.builtin.agents import build_agent

    assert ADAPTER.load_factory() is build_agent


def test_fallback_without_entry_points(monkeypatch):
    import importlib.metadata

    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: [])
    assert [a.name for a in list_adapters()] == ["builtin"]


def test_bad_factory_spec():
    with pytest.raises(ValueError, match="module:function"):
        AdapterInfo("x", "y", "no_colon").load_factory()
    assert AdapterInfo("x", "y", print).load_factory() is print
    assert registry.ENTRY_POINT_GROUP == "tagavlm.harness_adapters"
