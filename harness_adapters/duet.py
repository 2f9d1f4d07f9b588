"""Drop-in agent for a DUET checkout: any :class:`~tagavlm_plugin.agent_api.NavAgent` (TagaVLM by
default) behind DUET's agent contract (``../shared/docs/DESIGN.md`` §3, "DUET agent contract").

Inside DUET's ``map_nav_src/r2r/main_nav.py`` one line changes (README "Inside DUET, inside MapGPT, and
comparing runs")::

    from harness_adapters.duet import TagaVLMDuetAgent as GMapNavAgent   # was: from r2r.agent import GMapNavAgent

and DUET's usual evaluation runs with our options on its command line (``--tagavlm_config``,
``--tagavlm_set``, ``--tagavlm_agent``; see :mod:`harness_adapters.harness_agent`, which holds what
DUET and MapGPT share: option reading, agent building, :class:`CurrentEnv`, ``test()``).
R4R is the same line: DUET runs it through the same ``main_nav.py`` (``--dataset r4r``) and env, with
``R4R_{split}_enc.json`` and the same ``{path_id}_{j}`` ids; nothing in the adapter differs.

REVERIE: in ``map_nav_src/reverie/main_nav_obj.py`` the agent import
(``from reverie.agent_obj import GMapObjectNavAgent``) becomes::

    from harness_adapters.duet import TagaVLMDuetAgent as GMapObjectNavAgent

Its observations' ``obj_ids`` get their boxes from ``BBoxes.json`` (``args.anno_dir``, where DUET
reads it, or ``--tagavlm_boxes FILE``), the agent's grounding step runs when an episode ends, and
each result carries DUET's ``pred_objid``, which ``ReverieObjectNavBatch.eval_metrics`` scores.

DUET's ``build_dataset`` calls ``AutoTokenizer.from_pretrained('bert-base-uncased')``
(``models/vlnbert_init.py`` ``get_tokenizer``) before any agent exists and never uses the result; offline,
put a ``bert-base-uncased`` tokenizer folder in the directory DUET runs from (``map_nav_src/``), or
run with ``HF_HUB_OFFLINE=1`` on a Hugging Face cache that holds it (README).

What the adapter does per batch (``rollout``): ``env.reset()`` once, then the one episode loop
(:mod:`harness_adapters.loop`) with at most ``max_action_len`` decisions.
A move teleports with ``env.env.sims[i].newEpisode`` to the action's last
viewpoint, looking along the view (``pointId``) in which that viewpoint was seen from the hop
before it, exactly as DUET's own ``make_equiv_action`` does; then ``env._get_obs()`` refreshes.
The loop hides the privileged keys and refuses a hop over an edge the agent has not observed.
"""
from __future__ import annotations

from harness_adapters.harness_agent import (  # noqa: F401  (DUET-side names, re-exported)
    DEFAULT_AGENT,
    MAX_ACTION_LEN_ARG,
    TAGAVLM_AGENT_ARG,
    TAGAVLM_CONFIG_ARG,
    TAGAVLM_OVERRIDES_ARG,
    CurrentEnv,
    HarnessNavAgent,
    build_agent_from_args,
    build_tagavlm_from_args,
    episode_from_observation,
    tagavlm_options,
    tagavlm_options_parser,
)
from harness_adapters.loop import EpisodeRecord
from harness_adapters.observations import visible_observation  # noqa: F401
from harness_adapters.registry import AdapterInfo
from tagavlm_plugin.agent_api import Action
from tagavlm_plugin.geometry import view_angles


class TagaVLMDuetAgent(HarnessNavAgent):
    """DUET's agent contract: ``TagaVLMDuetAgent(args, env, rank=0)``; ``test()``, ``rollout()``, ``get_results()``.

    ``agent`` defaults to the agent named by ``--tagavlm_agent`` (TagaVLM, built from
    ``--tagavlm_config``); pass a NavAgent, or a callable ``(current_env) -> NavAgent``, to run
    another one inside DUET instead. Works for any ``env.batch_size``.
    """

    def move(self, i: int, ob: dict, action: Action, record: EpisodeRecord) -> None:
        """Teleport to the path's last viewpoint, facing the view in which it was seen (DUET's
        ``make_equiv_action``)."""
        heading, elevation = view_angles(record.view_toward(ob["viewpoint"], action.path))
        self.env.env.sims[i].newEpisode([record.scan], [action.path[-1]], [heading], [elevation])


ADAPTER = AdapterInfo(
    name="duet",
    description="DUET drop-in: TagaVLMDuetAgent(args, env, rank=0) wraps any NavAgent (TagaVLM or "
                "--tagavlm_agent NAME); teleporting moves",
    agent_factory=f"{__name__}:TagaVLMDuetAgent",
)
"""Entry point of group ``tagavlm.harness_adapters`` (``setup.py``); the factory is the agent class."""
