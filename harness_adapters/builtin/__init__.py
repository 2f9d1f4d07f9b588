"""The built-in MatterSim-free R2R harness: DUET-exact navigation graphs and candidates, R2R
episodes, a DUET-compatible batch env with MatterSim-style sims, metrics, leaderboard submission,
baseline agents and the resumable ``tagavlm eval`` runner.

Importing this package is cheap (no numpy/networkx); import the submodules you need:
``connectivity``, ``candidates``, ``episodes``, ``env``, ``metrics``, ``submission``,
``baselines``, ``agents``, ``runner``, ``evaluate``.
"""
from harness_adapters.registry import AdapterInfo

ADAPTER = AdapterInfo(
    name="builtin",
    description="MatterSim-free R2R harness on the Matterport3D navigation graphs (DUET conventions)",
    agent_factory="harness_adapters.builtin.agents:build_agent",
)

__all__ = ["ADAPTER"]
