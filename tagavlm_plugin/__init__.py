"""TagaVLM: topology-aware global action reasoning for vision-language navigation.

Harness-independent core: the STAR-Att model, the online topological map, the interleaved
navigation prompt and the agent. Nothing here imports a harness; see ``harness_adapters``.
"""
__version__ = "0.1.0"
