"""TagaVLM in the built-in harness: the agent factory registered as ``tagavlm``.

``tagavlm eval --config eval_configs/r2r_val_unseen_tagavlm_0.5b.yaml`` builds the agent from the
config's ``agent_options`` section, a :class:`~tagavlm_plugin.agent.TagaVLMAgentConfig` mapping:
a bad key or value fails as ``agent_options.<field>``. Fields the eval config already decides
are inherited when ``agent_options`` leaves them out: the decision budget (``max_decisions``) and
the model batch (``batch_size``, the harness's episodes per ``act_batch``; also the grounding
prompts per forward). ``agent_options.grounding`` (``enabled``, ``system_prompt``;
:class:`~tagavlm_plugin.grounding.GroundingConfig`) switches the REVERIE grounding step; on a dataset
without objects (R2R, R4R) it is never called.
"""
from __future__ import annotations

from typing import Any

from tagavlm_plugin.agent_api import NavAgent
from tagavlm_plugin.config_utils import ConfigError, from_dict

AGENT_NAME = "tagavlm"
INHERITED_FIELDS = ("max_decisions", "batch_size")
"""Agent options taken from the eval config when ``agent_options`` does not set them."""


def agent_config_from_eval_config(eval_config: Any) -> Any:
    """The validated :class:`TagaVLMAgentConfig` of an ``EvalConfig``."""
    from tagavlm_plugin.agent import TagaVLMAgentConfig

    options = dict(getattr(eval_config, "agent_options", None) or {})
    for name in INHERITED_FIELDS:
        if name not in options and getattr(eval_config, name, None) is not None:
            options[name] = getattr(eval_config, name)
    config = from_dict(TagaVLMAgentConfig, options, "agent_options")
    harness_budget = getattr(eval_config, "max_decisions", None)
    if harness_budget is not None and config.max_decisions > harness_budget:
        raise ConfigError(f"agent_options.max_decisions={config.max_decisions} exceeds max_decisions="
                          f"{harness_budget}: the harness would end episodes before the agent's budget fall-back")
    return config


def build_tagavlm_agent(eval_config: Any, env: Any) -> NavAgent:
    """Factory for ``register_agent``: ``(eval_config, env) -> TagaVLMAgent`` (loads the checkpoint)."""
    from harness_adapters.camera_poses import open_image_store
    from tagavlm_plugin.agent import TagaVLMAgent

    config = agent_config_from_eval_config(eval_config)
    return TagaVLMAgent.from_config(config, store_opener=open_image_store)
