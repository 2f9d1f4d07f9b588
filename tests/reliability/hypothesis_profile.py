"""The fixed ``hypothesis`` profile of the reliability tests: deterministic, no time limits.

``derandomize=True`` draws the same examples on every run and machine (CI cannot flake on a new
example), ``database=None`` keeps no example store in the checkout, and ``deadline=None`` because
the machine, not the input, decides how long one CLI call takes. ``max_examples`` is per test and
kept modest so the whole module stays within its time budget on 2 cores.
"""
from __future__ import annotations

from hypothesis import HealthCheck, settings

FUZZ_EXAMPLES = 12
"""Examples per fuzz test: each is a full CLI call."""


def fuzz_settings(max_examples: int = FUZZ_EXAMPLES) -> settings:
    return settings(max_examples=max_examples, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
