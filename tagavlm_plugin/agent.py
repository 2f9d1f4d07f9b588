"""TagaVLM as a navigating agent: topological map -> INP -> STAR-Att VLM -> one action per step.

Harness-independent (:class:`~tagavlm_plugin.agent_api.NavAgent`): any harness that hands over
typed :class:`~tagavlm_plugin.agent_api.Observation` objects drives it with ``reset_batch`` /
``act_batch``. Per episode the agent keeps

* a :class:`~tagavlm_plugin.topo_map.TopoMap`, updated from each observation's ``viewpoint``,
  ``position`` and ``candidates`` (each a viewpoint, its position and the view it is seen in);
* a visual-token cache keyed on the node image spec (:class:`~tagavlm_plugin.prompt.NodeImage`), so
  a panorama or a candidate's view strip is encoded once per episode: a candidate's spec changes
  (and is encoded again) only when another visited node sees it;
* the probability of stop at every node it stood on (for the budget fall-back).

**Constrained scoring** (``decode: constrained``, the default). One forward of the prompt with a
KV cache gives the first answer token's distribution; the remaining tokens of every valid answer
(``<stop>`` and ``<node>i</node>`` for each node of the action space, each closed by ``<|im_end|>``)
are scored in batched continuations on copies of that cache. ``log P(answer)`` is the sum of its
token log-probabilities; a softmax over the valid answers gives a probability per action that sums
to 1 over the action space, and the agent takes the most probable one. The model can therefore
never produce an invalid answer, unlike free generation.

``decode: generate``: greedy generation, parse the answer, and treat anything unparseable or
outside the action space as stop. Special tokens that no valid answer contains (``<image>`` first
of all: fed back, it would be read as an image placeholder) are never generated.

**Compatibility profile** (``compat: ours | authors``). ``authors`` reproduces the authors'
evaluation of their released checkpoints; ``ours`` (the default) is this project's behaviour. The
profile sets every switch of :class:`FidelityOptions` and ``decode`` / ``budget_fallback`` /
``max_new_tokens``; a switch set explicitly wins. :meth:`TagaVLMAgentConfig.fidelity_report` names
them all (``tagavlm eval`` writes it to ``run.json`` and ``metrics.json``); ``docs/FIDELITY.md`` explains each.

**Budget.** At the ``max_decisions``-th decision a move is overridden: ``budget_fallback:
best_scored`` goes to the visited node where the model gave stop its highest probability (DUET's
rule; staying put means stop), ``authors`` walks back to the start node as their release did.
Global actions become ``Action.move(topo_map.path_to(target))``: every hop an observed edge.

**Batching.** Prompts of an ``act_batch`` call are run ``batch_size`` at a time, left-padded (the
model derives positions from the mask), with each row's node distance matrix zero-padded to the
largest node count. Batch size does not change the decisions (tested).

**Grounding** (REVERIE; ``grounding: {enabled, system_prompt}``, :class:`~tagavlm_plugin.grounding.
GroundingConfig`). When an episode of a grounding task ends, the harness loop calls
:meth:`TagaVLMAgent.ground_batch` with the final observations: the candidates are the observation's
``objects`` in order, each shown by its box cropped from its largest sighting's view in the agent's
image store (``grounding.object_crops`` / ``object_image``; 640 x 480 boxes scaled to the store's
size), in the grounding prompt (``grounding.build_grounding_prompt``). Its ``<obj>k</obj>`` answers
are scored by the constrained scorer whatever ``decode`` is (so the answer is always a candidate);
images go through the same processor, pixel dtype and pooling rule as node images, and prompts are
batched ``batch_size`` at a time, left-padded. The crops are no topological nodes: node distances
are all zero, so STAR-Att adds no bias, and the authors' decode-time bias is not applied (the
authors' release has no grounding step; ``fidelity_report`` says ``grounding: ours``). No object
visible: no prediction, no model call. ``enabled: false``: :attr:`grounds_objects` is False and
every prediction is ``None``.

The agent never reads the privileged observation keys (``gt_path``, ``distance``, ``path_id``).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import torch

from .agent_api import Action, Episode, NavAgent, Observation, as_observation
from .config_utils import AGENT_OPTIONS_SECTION, ConfigError, from_dict, read_agent_options
from .constants import MAX_DECISIONS
from .decoding import ConstrainedDecoder, DecodingContext, decoder_class, decoder_names
from .errors import missing_path_message
from .grounding import GroundingConfig, GroundingPrompt, build_grounding_prompt, object_crops, object_image
from .image_stores import STORE_PATH_FIELDS, ImageStore, ImageStoreConfig, node_image, open_image_store
from .processing import TagaVLMProcessor
from .prompt import (
    ANSWER_END,
    AUTHORS_SYSTEM_PROMPT,
    IM_END,
    NODE_ANSWER_TEMPLATE,
    STOP_ANSWER,
    NavPrompt,
    NodeImage,
    NodeOrder,
    PromptConfig,
    build_prompt,
)
from .star_attention import STAR_CHOICES, resolve_star_attention
from .topo_map import CandidateObs, TopoMap

BudgetFallback = Literal["best_scored", "authors"]
DType = Literal["float32", "bfloat16", "float16"]
TORCH_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
STOP_KEY = "stop"
"""Key of the stop action in :attr:`Action.scores` (moves are keyed by viewpoint id)."""
EVAL_CONFIG_AGENT_SECTION = AGENT_OPTIONS_SECTION
Compat = Literal["ours", "authors"]
PromptText = Literal["ours", "authors"]
Vocabulary = Literal["checkpoint", "tokenizer"]
DistanceSource = Literal["shortest", "floyd"]
AnswerParsing = Literal["ours", "authors"]
PixelDType = Literal["model", "float16"]
AUTHORS_MAX_NEW_TOKENS = 4096
"""The authors' generation limit (``max_new_tokens`` of their ``infer_llava_nav``); they stop at end-of-turn."""
ANSWER_DIGITS = "0123456789"
"""Characters of a node index: their tokens are part of valid answers and are never suppressed."""


@dataclass
class FidelityOptions:
    """The switches between our behaviour and the authors' evaluation (``docs/FIDELITY.md``).

    ``None`` = the value of the config's ``compat`` profile (:data:`PROFILES`); resolved when the
    agent config is built, so after that every field holds a value.
    """

    prompt_text: PromptText | None = None
    """``authors``: their ``conv_qwen_nav`` system prompt byte for byte and the instruction as the
    dataset gives it; ``ours``: our system prompt and whitespace-normalised instructions."""
    node_order: NodeOrder | None = None
    """``first_observation`` (authors: the current slot may hold another node after a backtrack)
    or ``visit`` (ours); see ``PromptConfig.node_order``."""
    decode_star_bias: bool | None = None
    """True: the authors' decode-time STAR bias on generated tokens (``star_attention``), for both
    ``generate`` and the continuation tokens of constrained scoring."""
    vocabulary: Vocabulary | None = None
    """``tokenizer``: answer over the first ``len(tokenizer)`` ids only, as the authors' loader
    truncates the LM head; ``checkpoint``: the full stored vocabulary."""
    distances: DistanceSource | None = None
    """``floyd``: DUET ``FloydGraph``'s distances (authors); ``shortest``: true shortest paths
    through visited nodes (ours)."""
    fp16_distances: bool | None = None
    """True: distances rounded to float16 (through float32, as the authors' arrays go) before STAR."""
    pool_single_image: bool | None = None
    """False: a prompt with a single node image feeds it unpooled (730 tokens), as the authors' code
    does; True: every image pooled alike (82 tokens)."""
    answer_parsing: AnswerParsing | None = None
    """``generate`` only. ``authors``: "stop" anywhere -> stop, else the first number of the text
    if "node" occurs (fewer than 3 digits, a node index, not the node stood on), anything else ->
    stop; ``ours``: the first well-formed ``<stop>`` / ``<node>i</node>`` in the action space."""
    pixel_dtype: PixelDType | None = None
    """``float16``: pixel values rounded to float16 before the vision tower (then cast to the model's
    dtype), as the authors' processor casts them in any model dtype; ``model``: the model's dtype."""


PROFILES: dict[str, dict[str, Any]] = {
    "ours": {"prompt_text": "ours", "node_order": "visit", "decode_star_bias": False,
             "vocabulary": "checkpoint", "distances": "shortest", "fp16_distances": False,
             "pool_single_image": True, "answer_parsing": "ours", "pixel_dtype": "model",
             "decode": "constrained", "budget_fallback": "best_scored", "max_new_tokens": 16},
    "authors": {"prompt_text": "authors", "node_order": "first_observation", "decode_star_bias": True,
                "vocabulary": "tokenizer", "distances": "floyd", "fp16_distances": True,
                "pool_single_image": False, "answer_parsing": "authors", "pixel_dtype": "float16",
                "decode": "generate", "budget_fallback": "authors", "max_new_tokens": AUTHORS_MAX_NEW_TOKENS},
}
"""Each ``compat`` profile's value for every :class:`FidelityOptions` field plus ``decode``,
``budget_fallback`` and ``max_new_tokens``."""


@dataclass
class TagaVLMAgentConfig:
    """Options of :class:`TagaVLMAgent` (the ``agent_options`` section of a TagaVLM eval config)."""

    checkpoint: Path | None = None
    """Local checkpoint folder (our format, or the authors' / LLaVA-OneVision layouts, converted on
    load). Required by :meth:`TagaVLMAgent.from_config`; nothing is ever downloaded."""
    tokenizer: Path | None = None
    """Tokenizer folder; defaults to ``checkpoint``."""
    image_store: ImageStoreConfig = field(default_factory=ImageStoreConfig)
    """Where node images come from (panoramas for visited nodes, discrete views for candidates)."""
    prompt: PromptConfig = field(default_factory=PromptConfig)
    """INP variant (layout, action space, text map): the paper's ablations."""
    compat: Compat = "ours"
    """Compatibility profile: ``authors`` reproduces the authors' evaluation (the default of the
    released checkpoints' eval configs), ``ours`` this project's behaviour. Sets every
    :class:`FidelityOptions` switch, ``decode``, ``budget_fallback`` and ``max_new_tokens`` not set
    explicitly."""
    fidelity: FidelityOptions = field(default_factory=FidelityOptions)
    """Single switches of the profile (``docs/FIDELITY.md``); unset ones follow ``compat``."""
    decode: str | None = None
    """The decoder (:mod:`tagavlm_plugin.decoding`'s registry): ``constrained`` scores every valid
    answer; ``generate`` is free greedy generation + parsing; any registered name works.
    Unset: the profile's (``ours``: constrained, ``authors``: generate)."""
    budget_fallback: BudgetFallback | None = None
    """At the last decision: ``best_scored`` = go to the node with the highest stop probability
    (needs ``constrained``); ``authors`` = walk back to the start node (their release). Unset: the
    profile's (``ours``: best_scored, ``authors``: authors)."""
    max_decisions: int = MAX_DECISIONS
    """Decisions per episode (DUET's ``max_action_len``); the fall-back runs at the last one."""
    max_new_tokens: int | None = None
    """``generate`` only: most tokens generated per decision; generation ends earlier at end-of-turn.
    Unset: the profile's (``ours``: 16, an answer needs about 6; ``authors``: their 4,096, so a
    model that rambles past 16 tokens is parsed on its whole text, as theirs is)."""
    batch_size: int = 4
    """Prompts per model forward; an ``act_batch`` call is split into chunks of this size."""
    continuation_batch_size: int = 64
    """Answer continuations scored per forward (each holds a copy of its prompt's KV cache)."""
    vision_batch_size: int = 32
    """Images per vision-tower forward."""
    device: str = "cpu"
    """torch device string (``cuda``, ``cuda:1``, ``cpu``); the model is moved there."""
    dtype: DType = "float32"
    """Model weights' dtype."""
    use_star: bool = True
    """False: all node distances are passed as 0, so STAR adds no bias (the no-STAR ablation for a
    checkpoint trained with STAR). A checkpoint built without STAR ignores distances anyway."""
    visual_cache: bool = True
    """Encode each distinct node image once per episode; False re-encodes every step (benchmarks)."""
    attention: str = "auto"
    """STAR attention kernel: ``auto`` (the fastest exact one measured: ``star_sdpa``, see
    ``star_attention.resolve_star_attention``), ``star_sdpa``, ``star_flex`` or ``star_eager``."""
    grounding: GroundingConfig = field(default_factory=GroundingConfig)
    """The REVERIE grounding step (``enabled``, ``system_prompt``); ``docs/BENCHMARKS.md``. Our step:
    the authors' release has none, so no profile changes it."""

    def __post_init__(self) -> None:
        if self.compat not in PROFILES:
            raise ConfigError(f"compat: {self.compat!r} is not one of {list(PROFILES)}")
        profile = PROFILES[self.compat]
        if isinstance(self.fidelity, dict):
            self.fidelity = from_dict(FidelityOptions, self.fidelity, "fidelity")
        if isinstance(self.grounding, dict):
            self.grounding = from_dict(GroundingConfig, self.grounding, "grounding")
        unset = [f.name for f in dataclasses.fields(FidelityOptions) if getattr(self.fidelity, f.name) is None]
        self.fidelity = dataclasses.replace(self.fidelity, **{name: profile[name] for name in unset})
        if self.decode is None:
            self.decode = profile["decode"]
        if self.budget_fallback is None:
            self.budget_fallback = profile["budget_fallback"]
        if self.max_new_tokens is None:
            self.max_new_tokens = profile["max_new_tokens"]
        default_prompt = PromptConfig()
        for name in ("node_order", "normalise_instruction"):
            if getattr(self.prompt, name) != getattr(default_prompt, name):
                raise ConfigError(f"prompt.{name}: set by the compatibility profile; use fidelity."
                                  f"{'node_order' if name == 'node_order' else 'prompt_text'} instead")
        for name in ("max_decisions", "max_new_tokens", "batch_size", "continuation_batch_size",
                     "vision_batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name}: must be an integer >= 1, got {value!r}")
        if self.decode not in decoder_names():
            raise ConfigError(f"decode: {self.decode!r} is not one of {decoder_names()}")
        if self.budget_fallback not in ("best_scored", "authors"):
            raise ConfigError(f"budget_fallback: {self.budget_fallback!r} is not one of ['best_scored', 'authors']")
        if self.budget_fallback == "best_scored" and not decoder_class(self.decode).scores_answers:
            scoring = [name for name in decoder_names() if decoder_class(name).scores_answers]
            raise ConfigError(f"budget_fallback: 'best_scored' needs stop probabilities, which decode: "
                              f"{self.decode} does not compute (decoders that do: {scoring}); use "
                              f"budget_fallback: authors with decode: {self.decode}")
        if self.attention not in STAR_CHOICES:
            raise ConfigError(f"attention: {self.attention!r} is not one of {list(STAR_CHOICES)}")
        if self.dtype not in TORCH_DTYPES:
            raise ConfigError(f"dtype: {self.dtype!r} is not one of {list(TORCH_DTYPES)}")
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ConfigError(f"device: {self.device!r} is not a torch device ({exc})") from None
        for name in ("checkpoint", "tokenizer"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, Path(value))

    def fidelity_report(self) -> dict[str, Any]:
        """The profile and the resolved value of every switch (what ``tagavlm eval`` records), and
        ``grounding``: ``ours`` (this project's REVERIE grounding step, which the authors' release
        does not have, under either profile) or ``off``."""
        return {"compat": self.compat, "decode": self.decode, "budget_fallback": self.budget_fallback,
                "max_new_tokens": self.max_new_tokens, **dataclasses.asdict(self.fidelity),
                "grounding": "ours" if self.grounding.enabled else "off"}

    def effective_prompt(self) -> PromptConfig:
        """``prompt`` with the profile's prompt switches applied (system text, node order, instruction)."""
        authors_text = self.fidelity.prompt_text == "authors"
        system = self.prompt.system_prompt
        if system is None and authors_text:
            system = AUTHORS_SYSTEM_PROMPT
        return dataclasses.replace(self.prompt, system_prompt=system, node_order=self.fidelity.node_order,
                                   normalise_instruction=not authors_text)


def load_agent_config(path: str | Path, overrides: Sequence[str] = ()) -> TagaVLMAgentConfig:
    """A :class:`TagaVLMAgentConfig` from a YAML file: an eval config (its ``agent_options``
    section) or a bare agent-options mapping; ``key=value`` overrides apply to those options."""
    return from_dict(TagaVLMAgentConfig, read_agent_options(path, list(overrides)))


@dataclass
class AgentStats:
    """Counters for benchmarks and logs (cumulative since construction)."""

    decisions: int = 0
    image_lookups: int = 0
    """Node images the prompts needed (one per node per decision)."""
    images_encoded: int = 0
    """Images run through the vision tower (identical images of one forward are encoded once)."""
    image_cache_hits: int = 0
    model_seconds: float = 0.0
    vision_seconds: float = 0.0
    groundings: int = 0
    """Grounding prompts scored (one per episode ended with at least one visible object)."""
    grounding_images: int = 0
    """Object crops run through the vision tower for them."""
    grounding_seconds: float = 0.0
    """Wall time of the grounding step (crops, vision tower and scoring)."""


@dataclass
class _EpisodeState:
    episode: Episode
    topo_map: TopoMap = field(default_factory=TopoMap)
    decisions: int = 0
    expected_viewpoint: str | None = None
    stop_probability: dict[str, float] = field(default_factory=dict)
    """viewpoint -> highest P(stop) the model gave while standing there."""
    visual_tokens: dict[NodeImage, torch.Tensor] = field(default_factory=dict)
    """node image spec -> (T, H) visual tokens on the model's device (the last prompt's nodes)."""
    unpooled_tokens: dict[NodeImage, torch.Tensor] = field(default_factory=dict)
    """The same for images fed unpooled (``pool_single_image: false``)."""

    def token_cache(self, pooled: bool) -> dict[NodeImage, torch.Tensor]:
        """The cache for pooled or unpooled visual tokens."""
        return self.visual_tokens if pooled else self.unpooled_tokens


def _candidates(ob: Observation) -> list[CandidateObs]:
    return [CandidateObs(c.viewpoint, c.position, c.view_index) for c in ob.candidates]


class TagaVLMAgent(NavAgent):
    """TagaVLM behind the :class:`NavAgent` contract; see the module docstring.

    ``TagaVLMAgent(config, model, tokenizer, image_store)`` with an already built model (tests,
    notebooks), or :meth:`from_config` to load a local checkpoint and open the image store.
    """

    name = "tagavlm"
    requires_privileged = False
    typed_observations = True
    grounds_objects = True
    """False on an agent built with ``grounding: {enabled: false}`` (set per instance)."""

    def __init__(self, config: TagaVLMAgentConfig, model: Any, tokenizer: Any, image_store: ImageStore) -> None:
        self.config = config
        self.device = torch.device(config.device)
        self.model = model.to(device=self.device, dtype=TORCH_DTYPES[config.dtype]).eval()
        self.tokenizer = tokenizer
        self.processor = TagaVLMProcessor.from_model_config(tokenizer, model.config, padding_side="left")
        self.image_store = image_store
        self.max_decisions = config.max_decisions
        if not config.grounding.enabled:
            self.grounds_objects = False  # type: ignore[misc]  # per instance: the harness then asks for nothing
        self.stats = AgentStats()
        self._end_id = tokenizer.convert_tokens_to_ids(IM_END)
        if self._end_id is None or self._end_id == getattr(tokenizer, "unk_token_id", object()):
            raise ValueError(f"tokenizer has no {IM_END!r} token (needed to close every answer)")
        self._answer_ids: dict[str, list[int]] = {}
        self._states: list[_EpisodeState] = []
        self._prompt_config = config.effective_prompt()
        self.fidelity = config.fidelity
        vocab_size = int(model.config.text_config.vocab_size)
        self._vocab_limit = min(len(tokenizer), vocab_size) if self.fidelity.vocabulary == "tokenizer" else vocab_size
        """Answers are read from logits[..., :limit] (the authors' loader truncates the LM head to it)."""
        self._suppressed = self._suppressed_token_ids(vocab_size)
        self.decoder = decoder_class(config.decode)(DecodingContext(
            model=self.model, tokenizer=tokenizer, processor=self.processor, device=self.device,
            vocab_limit=self._vocab_limit, end_id=self._end_id, pad_id=int(self.processor.pad_token_id),
            suppressed=self._suppressed, answer_tokens=self._answer_tokens,
            continuation_batch_size=config.continuation_batch_size, max_new_tokens=config.max_new_tokens,
            answer_parsing=self.fidelity.answer_parsing))
        self._constrained: ConstrainedDecoder | None = None
        """The constrained scorer when ``decode`` is another decoder (grounding, ``_score_answers``)."""

    def fidelity_report(self) -> dict[str, Any]:
        """The compatibility profile and every resolved switch (see :class:`FidelityOptions`)."""
        return self.config.fidelity_report()

    def _suppressed_token_ids(self, vocab_size: int) -> list[int]:
        """Ids ``decode: generate`` may never produce: the image placeholder, every special or added
        token no valid answer contains, and (``vocabulary: tokenizer``) ids past the tokenizer."""
        answer_ids = set(self.processor.encode_text(STOP_ANSWER + ANSWER_END))
        answer_ids |= set(self.processor.encode_text(NODE_ANSWER_TEMPLATE.format(index=ANSWER_DIGITS) + ANSWER_END))
        answer_ids |= {i for digit in ANSWER_DIGITS for i in self.processor.encode_text(digit)}
        special = set(getattr(self.tokenizer, "all_special_ids", []) or [])
        special |= set(getattr(self.tokenizer, "added_tokens_decoder", {}) or {})
        special.add(int(self.model.config.image_token_id))
        suppressed = {i for i in special if 0 <= i < vocab_size} - answer_ids
        suppressed |= set(range(self._vocab_limit, vocab_size))
        return sorted(suppressed)

    @classmethod
    def from_config(cls, config: TagaVLMAgentConfig, image_store: ImageStore | None = None,
                    store_opener: Callable[[ImageStoreConfig], ImageStore] | None = None) -> "TagaVLMAgent":
        """Load the checkpoint (any layout ``checkpoints.load_tagavlm`` reads; local files only), its
        tokenizer (or ``config.tokenizer``), and open the image store unless ``image_store`` is given.
        Every input path is checked first, then the store is opened with ``store_opener`` (harness
        adapters pass theirs: ``skybox_render`` needs the camera poses they read), then weights load."""
        if config.checkpoint is None:
            raise ConfigError("checkpoint: a local checkpoint folder is required to build TagaVLM")
        if not Path(config.checkpoint).is_dir():
            hint = f"a released checkpoint loads as it is or converted: `tagavlm convert SRC {config.checkpoint}`"
            raise ConfigError(missing_path_message("checkpoint", config.checkpoint, "folder not found", hint))
        if config.tokenizer is not None and not Path(config.tokenizer).is_dir():
            raise ConfigError(missing_path_message("tokenizer", config.tokenizer, "folder not found"))
        for name in STORE_PATH_FIELDS:
            path = getattr(config.image_store, name, None)
            if path is not None and not Path(path).exists():
                raise ConfigError(missing_path_message(f"image_store.{name}", path))
        from .checkpoints import load_tagavlm, load_tokenizer

        if image_store is None:  # fail on a bad store before loading weights
            image_store = (store_opener or open_image_store)(config.image_store)
        kernel = resolve_star_attention(config.attention, config.device)
        model, tokenizer = load_tagavlm(config.checkpoint, torch_dtype=TORCH_DTYPES[config.dtype], device=config.device,
                                        star_attn_implementation=kernel)
        if config.tokenizer is not None:
            tokenizer = load_tokenizer(config.tokenizer)
        if tokenizer is None:
            where = config.tokenizer or config.checkpoint
            raise ConfigError(f"tokenizer: no tokenizer files in {where}; set tokenizer: to a tokenizer folder")
        return cls(config, model, tokenizer, image_store)

    # ------------------------------------------------------------------ NavAgent
    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        self._states = [_EpisodeState(episode) for episode in episodes]

    def act_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None) -> list[Action]:
        indices = list(range(len(observations))) if indices is None else list(indices)
        if len(indices) != len(observations):
            raise ValueError(f"act_batch: {len(observations)} observations but {len(indices)} indices")
        states = []
        for ob, i in zip(observations, indices):
            if not 0 <= i < len(self._states):
                raise IndexError(f"act_batch: index {i} is outside the {len(self._states)} reset episodes")
            states.append(self._observe(self._states[i], ob))
        actions: list[Action | None] = [None] * len(states)
        pending = []
        for k, st in enumerate(states):
            if st.decisions >= self.max_decisions:  # a harness with a larger budget: nothing left to do
                actions[k] = Action.stop_here()
            else:
                pending.append(k)
        prompts = {k: build_prompt(states[k].episode.instruction, states[k].topo_map, self._prompt_config)
                   for k in pending}
        # Prompts whose images are fed unpooled (pool_single_image: false) have other token counts per
        # image, so they are batched apart; decisions do not depend on the batch (tested).
        groups: dict[bool, list[int]] = {}
        for k in pending:
            groups.setdefault(self._pooled(prompts[k]), []).append(k)
        for pooled, members in groups.items():
            for start in range(0, len(members), self.config.batch_size):
                chunk = members[start:start + self.config.batch_size]
                decided = self._decide([states[k] for k in chunk], [prompts[k] for k in chunk], pooled)
                for k, action in zip(chunk, decided):
                    actions[k] = action
        return actions  # type: ignore[return-value]

    def _pooled(self, prompt: NavPrompt) -> bool:
        """False for a single-image prompt under ``pool_single_image: false`` (the authors' code skips
        the pooling when a prompt holds one image)."""
        return self.fidelity.pool_single_image or len(prompt.nodes) > 1

    # ------------------------------------------------------------------ per step
    def _observe(self, st: _EpisodeState, ob: Observation) -> _EpisodeState:
        ob = as_observation(ob)
        for name in ("position", "candidates"):
            if getattr(ob, name) is None:
                raise KeyError(f"observation of {ob.instr_id or st.episode.instr_id} has no {name} "
                               f"(TagaVLM reads viewpoint, position, candidates)")
        viewpoint, position = ob.viewpoint, ob.position
        candidates = _candidates(ob)
        instr_id = ob.instr_id
        if instr_id is not None and instr_id != st.episode.instr_id:
            raise ValueError(f"observation of {instr_id} passed for episode {st.episode.instr_id} "
                             "(act_batch indices do not match reset_batch)")
        if st.expected_viewpoint is not None and viewpoint != st.expected_viewpoint:
            raise ValueError(f"episode {st.episode.instr_id}: the agent moved to {st.expected_viewpoint} but "
                             f"the observation is at {viewpoint}")
        st.topo_map.update(viewpoint, position, candidates)
        return st

    def _decide(self, states: list[_EpisodeState], prompts: list[NavPrompt], pooled: bool = True) -> list[Action]:
        inputs = self._model_inputs(states, prompts, pooled)
        started = time.perf_counter()
        with torch.inference_mode():
            choices, probabilities = self.decoder.decide(inputs, prompts)
        self.stats.model_seconds += time.perf_counter() - started
        return [self._to_action(st, prompt, answer, probs)
                for st, prompt, answer, probs in zip(states, prompts, choices, probabilities)]

    def _to_action(self, st: _EpisodeState, prompt: NavPrompt, answer: str,
                   probabilities: dict[str, float] | None) -> Action:
        st.decisions += 1
        self.stats.decisions += 1
        here = st.topo_map.current
        scores = None
        if probabilities is not None:
            scores = {STOP_KEY if prompt.valid_actions[a] is None else prompt.valid_actions[a]: p
                      for a, p in probabilities.items()}
            p_stop = scores[STOP_KEY]
            st.stop_probability[here] = max(p_stop, st.stop_probability.get(here, -math.inf))
        target = prompt.valid_actions[answer]
        if target is not None and st.decisions >= self.max_decisions:
            target = self._budget_target(st)
        if target is None or target == here:
            st.expected_viewpoint = here
            return Action.stop_here(scores)
        st.expected_viewpoint = target
        return Action.move(st.topo_map.path_to(target), scores)

    def _budget_target(self, st: _EpisodeState) -> str:
        """Where to end an episode whose budget ran out without a stop."""
        if self.config.budget_fallback == "authors":
            return st.episode.start_viewpoint
        # Highest stop probability over visited nodes; ties go to the earliest visited.
        return max(st.stop_probability, key=st.stop_probability.get)

    # ------------------------------------------------------------------ model inputs
    def _model_inputs(self, states: list[_EpisodeState], prompts: list[NavPrompt],
                      pooled: bool = True) -> dict[str, Any]:
        features = self._visual_tokens(states, prompts, pooled)  # (N, T, H), row-major node order
        inputs = self._text_inputs([prompt.text for prompt in prompts])
        width = inputs["input_ids"].shape[1]
        inputs["image_features"] = features
        most = max(len(prompt.nodes) for prompt in prompts)
        distances = torch.zeros((len(prompts), most, most), dtype=torch.float32)  # (B, K, K), zero-padded
        if self.config.use_star:  # all-zero distances = no STAR bias (the no-STAR ablation)
            for r, (st, prompt) in enumerate(zip(states, prompts)):
                n = len(prompt.nodes)
                distances[r, :n, :n] = self._node_distances(st, prompt)  # (N_r, N_r) metres
        inputs["node_distances"] = distances.to(self.device)
        if self.fidelity.decode_star_bias:
            # Expanded prompt length: each row is left-padded to `width`, then each image adds T - 1.
            images_per_row = max(len(prompt.nodes) for prompt in prompts)
            inputs["star_prompt_length"] = width + (features.shape[1] - 1) * images_per_row
        return inputs

    def _text_inputs(self, texts: Sequence[str]) -> dict[str, Any]:
        """``input_ids`` and ``attention_mask`` (B, L) of prompt texts, left-padded (the answer follows
        the last prompt token of every row; the model derives positions from the mask), on the device."""
        rows = [self.processor.encode_text(text) for text in texts]
        width = max(len(ids) for ids in rows)
        input_ids = torch.full((len(rows), width), int(self.processor.pad_token_id), dtype=torch.long)  # (B, L)
        attention_mask = torch.zeros((len(rows), width), dtype=torch.long)  # (B, L)
        for r, ids in enumerate(rows):
            input_ids[r, width - len(ids):] = torch.tensor(ids, dtype=torch.long)
            attention_mask[r, width - len(ids):] = 1
        return {"input_ids": input_ids.to(self.device), "attention_mask": attention_mask.to(self.device)}

    def _encode(self, images: Sequence[Any], pooled: bool) -> torch.Tensor:
        """(n, T, H) visual tokens of PIL images (one vision-tower forward): the processor, the profile's
        pixel dtype, the model's device and dtype. Node images and object crops both come through here."""
        pixels = self.processor.image_processor(list(images))  # (n, 3, S, S)
        if self.fidelity.pixel_dtype == "float16":
            pixels = pixels.to(torch.float16)  # the authors' processor output, in any model dtype
        pixels = pixels.to(self.device, dtype=self.model.dtype)
        return self.model.encode_images(pixels, pool=pooled)  # (n, T or T_unpooled, H)

    def _node_distances(self, st: _EpisodeState, prompt: NavPrompt) -> torch.Tensor:
        """(N, N) float32 metres between the prompt's nodes, from the source the profile names."""
        if self.fidelity.distances == "floyd":
            matrix = st.topo_map.floyd_distance_matrix(prompt.viewpoints)  # (N, N) float64
        else:
            matrix = prompt.node_distances  # (N, N) float64
        distances = torch.from_numpy(matrix.astype("float32"))  # the authors' arrays are float32
        if self.fidelity.fp16_distances:
            distances = distances.to(torch.float16).to(torch.float32)
        return distances

    def _visual_tokens(self, states: list[_EpisodeState], prompts: list[NavPrompt],
                       pooled: bool = True) -> torch.Tensor:
        """(N, T, H) visual tokens of every node of every prompt, encoding only cache misses."""
        missing: dict[tuple[str, NodeImage], list[_EpisodeState]] = {}
        for st, prompt in zip(states, prompts):
            if not self.config.visual_cache:
                st.token_cache(pooled).clear()
            self.stats.image_lookups += len(prompt.nodes)
            for node in prompt.nodes:
                if node.image in st.token_cache(pooled):
                    self.stats.image_cache_hits += 1
                else:
                    missing.setdefault((st.episode.scan, node.image), []).append(st)
        if missing:
            started = time.perf_counter()
            keys = list(missing)
            encoded = []
            with torch.inference_mode():
                for start in range(0, len(keys), self.config.vision_batch_size):
                    chunk = keys[start:start + self.config.vision_batch_size]
                    images = [node_image(self.image_store, scan, spec) for scan, spec in chunk]
                    encoded.append(self._encode(images, pooled))  # (n, T or T_unpooled, H)
            tokens = torch.cat(encoded)  # (M, T, H)
            for (scan, spec), row in zip(keys, tokens):
                for st in missing[(scan, spec)]:
                    st.token_cache(pooled)[spec] = row
            self.stats.images_encoded += len(keys)
            self.stats.vision_seconds += time.perf_counter() - started
        for st, prompt in zip(states, prompts):
            # A candidate's spec only grows (more observers) and a visited node keeps its panorama,
            # so a spec missing from the current prompt is never needed again: keep memory bounded.
            cache = st.token_cache(pooled)
            kept = {node.image: cache[node.image] for node in prompt.nodes}
            cache.clear()
            cache.update(kept)
        return torch.stack([st.token_cache(pooled)[node.image] for st, prompt in zip(states, prompts)
                            for node in prompt.nodes])  # (N, T, H)

    def _answer_tokens(self, answer: str) -> list[int]:
        """Token ids of ``answer`` + ``ANSWER_END``, encoded exactly as the SAP collator encodes targets."""
        ids = self._answer_ids.get(answer)
        if ids is None:
            ids = self._answer_ids[answer] = self.processor.encode_text(answer + ANSWER_END)
        return ids

    def _score_answers(self, inputs: dict[str, torch.Tensor], prompts: Sequence[Any]) -> list[dict[str, float]]:
        """P(answer) for every valid answer of every prompt (navigation or grounding), normalised per
        prompt (the constrained decoder's scores, whichever decoder the agent runs)."""
        decoder = self.decoder
        if not isinstance(decoder, ConstrainedDecoder):
            if self._constrained is None:
                self._constrained = ConstrainedDecoder(decoder.context)
            decoder = self._constrained
        return decoder.probabilities(inputs, prompts)

    # ------------------------------------------------------------------ grounding (REVERIE)
    def ground_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None
                     ) -> list[str | None]:
        """The predicted object id of each final observation: the most probable of its ``objects``
        (the first on ties), ``None`` where it has none or grounding is disabled (see the module
        docstring; :meth:`score_objects` gives the probabilities)."""
        return [None if scores is None else max(scores, key=scores.get)
                for scores in self.score_objects(observations, indices)]

    def score_objects(self, observations: Sequence[Observation], indices: Sequence[int] | None = None
                      ) -> list[dict[str, float] | None]:
        """``{obj_id: P(object)}`` over each final observation's ``objects`` (in their order, summing to
        1), ``None`` where it has no object (``objects`` None or empty: no model call) or grounding is
        disabled. ``indices`` map the observations onto the reset episodes, as in :meth:`act_batch`.
        The crops come from the observation's ``viewpoint`` (where the harness says the episode ended)
        and its episode's scan; every observation is checked before the model runs."""
        indices = list(range(len(observations))) if indices is None else list(indices)
        if len(indices) != len(observations):
            raise ValueError(f"ground_batch: {len(observations)} observations but {len(indices)} indices")
        results: list[dict[str, float] | None] = [None] * len(observations)
        if not self.grounds_objects:
            return results
        started = time.perf_counter()
        pending: dict[int, tuple[str, GroundingPrompt]] = {}  # k -> (scan, prompt)
        for k, (ob, i) in enumerate(zip(observations, indices)):
            if not 0 <= i < len(self._states):
                raise IndexError(f"ground_batch: index {i} is outside the {len(self._states)} reset episodes")
            st = self._states[i]
            ob = as_observation(ob)
            where = f"episode {st.episode.instr_id}"
            if ob.instr_id is not None and ob.instr_id != st.episode.instr_id:
                raise ValueError(f"ground_batch: observation of {ob.instr_id} passed for {where} "
                                 "(indices do not match reset_batch)")
            if not ob.objects:
                continue
            crops = object_crops(ob.objects, ob.viewpoint, where)
            try:
                prompt = build_grounding_prompt(st.episode.instruction, crops, self.config.grounding,
                                                normalise=self._prompt_config.normalise_instruction)
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
            pending[k] = (st.episode.scan, prompt)
        # Single-crop prompts are fed unpooled under pool_single_image: false, as single-node prompts are.
        groups: dict[bool, list[int]] = {}
        for k, (_, prompt) in pending.items():
            groups.setdefault(self.fidelity.pool_single_image or len(prompt.objects) > 1, []).append(k)
        for pooled, members in groups.items():
            for start in range(0, len(members), self.config.batch_size):
                chunk = members[start:start + self.config.batch_size]
                with torch.inference_mode():
                    inputs = self._grounding_inputs([pending[k] for k in chunk], pooled)
                    probabilities = self._score_answers(inputs, [pending[k][1] for k in chunk])
                for k, probs in zip(chunk, probabilities):
                    prompt = pending[k][1]
                    results[k] = {prompt.valid_actions[answer]: p for answer, p in probs.items()}
        self.stats.groundings += len(pending)
        self.stats.grounding_seconds += time.perf_counter() - started
        return results

    def _grounding_inputs(self, items: Sequence[tuple[str, GroundingPrompt]], pooled: bool) -> dict[str, Any]:
        """Model inputs of grounding prompts: their crops' visual tokens (row-major, the i-th
        ``<image>`` of a row its i-th object), left-padded text, and all-zero node distances (the crops
        are no map nodes: STAR adds no bias)."""
        crops = [(scan, crop) for scan, prompt in items for crop in prompt.objects]
        step = self.config.vision_batch_size
        features = torch.cat([
            self._encode([object_image(self.image_store, scan, crop) for scan, crop in crops[start:start + step]],
                         pooled)
            for start in range(0, len(crops), step)])  # (N, T, H)
        self.stats.grounding_images += len(crops)
        inputs = self._text_inputs([prompt.text for _, prompt in items])
        inputs["image_features"] = features
        most = max(len(prompt.objects) for _, prompt in items)
        inputs["node_distances"] = torch.zeros((len(items), most, most), dtype=torch.float32, device=self.device)
        return inputs


__all__ = ["TagaVLMAgent", "TagaVLMAgentConfig", "AgentStats", "load_agent_config", "STOP_KEY"]
