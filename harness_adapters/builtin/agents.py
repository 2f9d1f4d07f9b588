"""Agent registry of the built-in harness: ``register_agent(name, factory)`` / ``build_agent``.

A factory is called as ``factory(eval_config, env) -> NavAgent``. It owns the validation of
``eval_config.agent_options`` (a free mapping in :class:`EvalConfig`): map it onto the agent's own
options dataclass with ``config_utils.from_dict(Options, options, "agent_options")`` so that a bad
key fails as ``unknown config key agent_options.foo``. A factory may be registered as a
``"module:function"`` string so that heavy agents (TagaVLM imports torch) load only when built.
"""
from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Union

from tagavlm_plugin.agent_api import NavAgent
from tagavlm_plugin.config_utils import ConfigError, from_dict

if TYPE_CHECKING:
    from .env import R2RBatchEnv

AgentFactory = Callable[[Any, "R2RBatchEnv"], NavAgent]
OptionsValidator = Callable[[Any], Any]
"""``validator(eval_config) -> options``: the agent's validated ``agent_options`` (a dataclass),
without building the agent; ``ConfigError`` naming the field when they are wrong."""
_FACTORIES: dict[str, Union[AgentFactory, str]] = {}
_VALIDATORS: dict[str, Union[OptionsValidator, str]] = {}


def register_agent(name: str, factory: Union[AgentFactory, str], overwrite: bool = False,
                   options: Union[OptionsValidator, str, None] = None) -> None:
    """Make ``name`` buildable; ``factory`` is a callable or a lazy ``"module:function"`` string.

    ``options`` (same forms) validates ``agent_options`` alone: the harness calls it before any data
    is read or hashed (:func:`validate_agent_options`), so a bad key is refused at once, and only
    the ``Path`` fields of what it returns enter the run's fingerprint.
    """
    if not name or not isinstance(name, str):
        raise ValueError(f"agent name must be a non-empty string, got {name!r}")
    if name in _FACTORIES and not overwrite:
        raise ValueError(f"agent {name!r} is already registered (pass overwrite=True to replace it)")
    for spec in (factory, options):
        if isinstance(spec, str) and ":" not in spec:
            raise ValueError(f"lazy factory {spec!r} must look like 'module:function'")
    _FACTORIES[name] = factory
    _VALIDATORS.pop(name, None)
    if options is not None:
        _VALIDATORS[name] = options


def validate_agent_options(name: str, eval_config: Any) -> Any:
    """The validated ``agent_options`` of agent ``name`` (its registered validator), ``None`` when it
    registered none; an unknown agent raises ConfigError naming ``agent``."""
    if name not in _FACTORIES:
        raise ConfigError(f"agent: unknown agent {name!r} (available: {', '.join(available_agents())})")
    validator = _VALIDATORS.get(name)
    return None if validator is None else resolve_factory(validator)(eval_config)


def available_agents() -> list[str]:
    return sorted(_FACTORIES)


def resolve_factory(factory: Union[AgentFactory, str]) -> AgentFactory:
    """Import a ``"module:function"`` factory (or return a callable unchanged)."""
    if callable(factory):
        return factory
    module_name, attr = factory.split(":", 1)
    return getattr(importlib.import_module(module_name), attr)


def build_agent(name: str, eval_config: Any, env: "R2RBatchEnv") -> NavAgent:
    """Build the agent registered as ``name``; an unknown name raises ConfigError naming ``agent``."""
    if name not in _FACTORIES:
        raise ConfigError(f"agent: unknown agent {name!r} (available: {', '.join(available_agents())})")
    agent = resolve_factory(_FACTORIES[name])(eval_config, env)
    if not isinstance(agent, NavAgent):
        raise TypeError(f"factory of agent {name!r} returned {type(agent).__name__}, not a NavAgent")
    return agent


@dataclass(frozen=True)
class _NoOptions:
    """Options of an agent that takes none: any key is unknown."""


def _options(eval_config: Any) -> dict:
    return dict(getattr(eval_config, "agent_options", None) or {})


def _no_options(eval_config: Any) -> _NoOptions:
    return from_dict(_NoOptions, _options(eval_config), "agent_options")


def _random_options(eval_config: Any) -> Any:
    from .baselines import RandomAgentOptions

    return from_dict(RandomAgentOptions, _options(eval_config), "agent_options")


def _shortest_options(eval_config: Any) -> Any:
    from .baselines import ShortestAgentOptions

    return from_dict(ShortestAgentOptions, _options(eval_config), "agent_options")


def _shortest(eval_config: Any, env: "R2RBatchEnv") -> NavAgent:
    from .baselines import ShortestAgent

    opts = _shortest_options(eval_config)
    # Distances choose among REVERIE's goal viewpoints; an env without them still runs R2R.
    return ShortestAgent(env.shortest_paths, getattr(env, "shortest_distances", None),
                         oracle_object=opts.oracle_object)


def _random(eval_config: Any, env: "R2RBatchEnv") -> NavAgent:
    from .baselines import RandomAgent

    opts = _random_options(eval_config)
    seed = opts.seed if opts.seed is not None else int(getattr(eval_config, "seed", 0))
    return RandomAgent(seed=seed, max_moves=opts.max_moves)


def _stop(eval_config: Any, env: "R2RBatchEnv") -> NavAgent:
    from .baselines import StopAgent

    _no_options(eval_config)
    return StopAgent()


register_agent("shortest", _shortest, options=_shortest_options)
register_agent("random", _random, options=_random_options)
register_agent("stop", _stop, options=_no_options)
register_agent("tagavlm", "harness_adapters.builtin.tagavlm_factory:build_tagavlm_agent",
               options="harness_adapters.builtin.tagavlm_factory:agent_config_from_eval_config")
