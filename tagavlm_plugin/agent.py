"""TagaVLM as a navigating agent: topological map -> INP -> STAR-Att VLM -> one action per step.

Harness-independent (:class:`~tagavlm_plugin.agent_api.NavAgent`): any harness that hands over
DUET-shaped observations drives it with ``reset_batch`` / ``act_batch``. Per episode the agent keeps

* a :class:`~tagavlm_plugin.topo_map.TopoMap`, updated from each observation's ``viewpoint``,
  ``position`` and ``candidate`` list (``viewpointId``, ``position``, ``pointId``);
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

``decode: generate`` reproduces the authors: greedy generation, parse the first answer, and
treat anything unparseable or outside the action space as stop.

**Budget.** At the ``max_decisions``-th decision a move is overridden: ``budget_fallback:
best_scored`` goes to the visited node where the model gave stop its highest probability (DUET's
rule; staying put means stop), ``authors`` walks back to the start node as their release did.
Global actions become ``Action.move(topo_map.path_to(target))``: every hop an observed edge.

**Batching.** Prompts of an ``act_batch`` call are run ``batch_size`` at a time, left-padded (the
model derives positions from the mask), with each row's node distance matrix zero-padded to the
largest node count. Batch size does not change the decisions (tested).

The agent never reads the privileged observation keys (``gt_path``, ``distance``, ``path_id``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import torch
from transformers import DynamicCache

from .agent_api import Action, Episode, NavAgent
from .config_utils import ConfigError, load_config, read_yaml
from .constants import MAX_DECISIONS
from .image_stores import ImageStore, ImageStoreConfig, node_image, open_image_store
from .processing import TagaVLMProcessor
from .prompt import ANSWER_END, IM_END, NavPrompt, NodeImage, PromptConfig, build_prompt, valid_answer_index
from .topo_map import CandidateObs, TopoMap

DecodeMode = Literal["constrained", "generate"]
BudgetFallback = Literal["best_scored", "authors"]
DType = Literal["float32", "bfloat16", "float16"]
TORCH_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
STOP_KEY = "stop"
"""Key of the stop action in :attr:`Action.scores` (moves are keyed by viewpoint id)."""
EVAL_CONFIG_AGENT_SECTION = "agent_options"
"""Section of an eval config (``eval_configs/*.yaml``) that holds the agent's options."""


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
    decode: DecodeMode = "constrained"
    """``constrained``: score every valid answer; ``generate``: free greedy generation + parsing."""
    budget_fallback: BudgetFallback = "best_scored"
    """At the last decision: ``best_scored`` = go to the node with the highest stop probability
    (needs ``constrained``); ``authors`` = walk back to the start node (their release)."""
    max_decisions: int = MAX_DECISIONS
    """Decisions per episode (DUET's ``max_action_len``); the fall-back runs at the last one."""
    max_new_tokens: int = 16
    """``generate`` only: tokens generated per decision (an answer needs about 6)."""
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

    def __post_init__(self) -> None:
        for name in ("max_decisions", "max_new_tokens", "batch_size", "continuation_batch_size",
                     "vision_batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name}: must be an integer >= 1, got {value!r}")
        if self.decode not in ("constrained", "generate"):
            raise ConfigError(f"decode: {self.decode!r} is not one of ['constrained', 'generate']")
        if self.budget_fallback not in ("best_scored", "authors"):
            raise ConfigError(f"budget_fallback: {self.budget_fallback!r} is not one of ['best_scored', 'authors']")
        if self.budget_fallback == "best_scored" and self.decode != "constrained":
            raise ConfigError("budget_fallback: 'best_scored' needs stop probabilities, which only "
                              "decode: constrained computes; use budget_fallback: authors with decode: generate")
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


def load_agent_config(path: str | Path, overrides: Sequence[str] = ()) -> TagaVLMAgentConfig:
    """A :class:`TagaVLMAgentConfig` from a YAML file: an eval config (its ``agent_options``
    section) or a bare agent-options mapping; ``key=value`` overrides apply to those options."""
    data = read_yaml(path)
    if EVAL_CONFIG_AGENT_SECTION in data:
        section = data[EVAL_CONFIG_AGENT_SECTION]
        if not isinstance(section, dict):
            raise ConfigError(f"{path}: {EVAL_CONFIG_AGENT_SECTION} must be a mapping")
        data = section
    return load_config(TagaVLMAgentConfig, None, list(overrides), base=data)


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


def _candidates(ob: dict) -> list[CandidateObs]:
    out = []
    for k, cand in enumerate(ob["candidate"]):
        try:
            out.append(CandidateObs(cand["viewpointId"], cand["position"], int(cand["pointId"])))
        except KeyError as exc:
            raise KeyError(f"observation {ob.get('instr_id', '?')}: candidate[{k}] lacks key {exc.args[0]!r}") from None
    return out


class TagaVLMAgent(NavAgent):
    """TagaVLM behind the :class:`NavAgent` contract; see the module docstring.

    ``TagaVLMAgent(config, model, tokenizer, image_store)`` with an already built model (tests,
    notebooks), or :meth:`from_config` to load a local checkpoint and open the image store.
    """

    name = "tagavlm"
    requires_privileged = False

    def __init__(self, config: TagaVLMAgentConfig, model: Any, tokenizer: Any, image_store: ImageStore) -> None:
        self.config = config
        self.device = torch.device(config.device)
        self.model = model.to(device=self.device, dtype=TORCH_DTYPES[config.dtype]).eval()
        self.tokenizer = tokenizer
        self.processor = TagaVLMProcessor.from_model_config(tokenizer, model.config, padding_side="left")
        self.image_store = image_store
        self.max_decisions = config.max_decisions
        self.stats = AgentStats()
        self._end_id = tokenizer.convert_tokens_to_ids(IM_END)
        if self._end_id is None or self._end_id == getattr(tokenizer, "unk_token_id", object()):
            raise ValueError(f"tokenizer has no {IM_END!r} token (needed to close every answer)")
        self._answer_ids: dict[str, list[int]] = {}
        self._states: list[_EpisodeState] = []

    @classmethod
    def from_config(cls, config: TagaVLMAgentConfig) -> "TagaVLMAgent":
        """Load the checkpoint (any layout ``checkpoints.load_tagavlm`` reads; local files only), its
        tokenizer (or ``config.tokenizer``), and open the image store."""
        if config.checkpoint is None:
            raise ConfigError("checkpoint: a local checkpoint folder is required to build TagaVLM")
        if not Path(config.checkpoint).is_dir():
            raise ConfigError(f"checkpoint: {config.checkpoint} is not a folder")
        if config.tokenizer is not None and not Path(config.tokenizer).is_dir():
            raise ConfigError(f"tokenizer: {config.tokenizer} is not a folder")
        from .checkpoints import load_tagavlm, load_tokenizer

        image_store = open_image_store(config.image_store)  # fail on a bad path before loading weights
        model, tokenizer = load_tagavlm(config.checkpoint, torch_dtype=TORCH_DTYPES[config.dtype], device=config.device)
        if config.tokenizer is not None:
            tokenizer = load_tokenizer(config.tokenizer)
        if tokenizer is None:
            where = config.tokenizer or config.checkpoint
            raise ConfigError(f"tokenizer: no tokenizer files in {where}; set tokenizer: to a tokenizer folder")
        return cls(config, model, tokenizer, image_store)

    # ------------------------------------------------------------------ NavAgent
    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        self._states = [_EpisodeState(episode) for episode in episodes]

    def act_batch(self, observations: Sequence[dict], indices: Sequence[int] | None = None) -> list[Action]:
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
        prompts = {k: build_prompt(states[k].episode.instruction, states[k].topo_map, self.config.prompt)
                   for k in pending}
        for start in range(0, len(pending), self.config.batch_size):
            chunk = pending[start:start + self.config.batch_size]
            decided = self._decide([states[k] for k in chunk], [prompts[k] for k in chunk])
            for k, action in zip(chunk, decided):
                actions[k] = action
        return actions  # type: ignore[return-value]

    # ------------------------------------------------------------------ per step
    def _observe(self, st: _EpisodeState, ob: dict) -> _EpisodeState:
        try:
            viewpoint, position = ob["viewpoint"], ob["position"]
            candidates = _candidates(ob)
        except KeyError as exc:
            raise KeyError(f"observation lacks key {exc.args[0]!r} (TagaVLM reads viewpoint, position, "
                           f"candidate)") from None
        instr_id = ob.get("instr_id")
        if instr_id is not None and str(instr_id) != st.episode.instr_id:
            raise ValueError(f"observation of {instr_id} passed for episode {st.episode.instr_id} "
                             "(act_batch indices do not match reset_batch)")
        if st.expected_viewpoint is not None and viewpoint != st.expected_viewpoint:
            raise ValueError(f"episode {st.episode.instr_id}: the agent moved to {st.expected_viewpoint} but "
                             f"the observation is at {viewpoint}")
        st.topo_map.update(viewpoint, position, candidates)
        return st

    def _decide(self, states: list[_EpisodeState], prompts: list[NavPrompt]) -> list[Action]:
        inputs = self._model_inputs(states, prompts)
        started = time.perf_counter()
        with torch.inference_mode():
            if self.config.decode == "constrained":
                probabilities = self._score_answers(inputs, prompts)
                choices = [max(p, key=p.get) for p in probabilities]  # first max wins: stop, then node order
            else:
                probabilities = [None] * len(prompts)
                choices = self._generate(inputs, prompts)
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
    def _model_inputs(self, states: list[_EpisodeState], prompts: list[NavPrompt]) -> dict[str, torch.Tensor]:
        features = self._visual_tokens(states, prompts)  # (N, T, H), row-major node order
        rows = [self.processor.encode_text(prompt.text) for prompt in prompts]
        width = max(len(ids) for ids in rows)
        input_ids = torch.full((len(rows), width), int(self.processor.pad_token_id), dtype=torch.long)  # (B, L)
        attention_mask = torch.zeros((len(rows), width), dtype=torch.long)  # (B, L)
        for r, ids in enumerate(rows):  # left padding: the answer follows the last prompt token
            input_ids[r, width - len(ids):] = torch.tensor(ids, dtype=torch.long)
            attention_mask[r, width - len(ids):] = 1
        inputs = {"input_ids": input_ids.to(self.device), "attention_mask": attention_mask.to(self.device),
                  "image_features": features}
        most = max(len(prompt.nodes) for prompt in prompts)
        distances = torch.zeros((len(prompts), most, most), dtype=torch.float32)  # (B, K, K), zero-padded
        if self.config.use_star:  # all-zero distances = no STAR bias (the no-STAR ablation)
            for r, prompt in enumerate(prompts):
                n = len(prompt.nodes)
                distances[r, :n, :n] = torch.from_numpy(prompt.node_distances)  # (N_r, N_r) metres
        inputs["node_distances"] = distances.to(self.device)
        return inputs

    def _visual_tokens(self, states: list[_EpisodeState], prompts: list[NavPrompt]) -> torch.Tensor:
        """(N, T, H) visual tokens of every node of every prompt, encoding only cache misses."""
        missing: dict[tuple[str, NodeImage], list[_EpisodeState]] = {}
        for st, prompt in zip(states, prompts):
            if not self.config.visual_cache:
                st.visual_tokens.clear()
            self.stats.image_lookups += len(prompt.nodes)
            for node in prompt.nodes:
                if node.image in st.visual_tokens:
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
                    pixels = self.processor.image_processor(images).to(self.device, dtype=self.model.dtype)  # (n, 3, S, S)
                    encoded.append(self.model.encode_images(pixels))  # (n, T, H)
            tokens = torch.cat(encoded)  # (M, T, H)
            for (scan, spec), row in zip(keys, tokens):
                for st in missing[(scan, spec)]:
                    st.visual_tokens[spec] = row
            self.stats.images_encoded += len(keys)
            self.stats.vision_seconds += time.perf_counter() - started
        for st, prompt in zip(states, prompts):
            # A candidate's spec only grows (more observers) and a visited node keeps its panorama,
            # so a spec missing from the current prompt is never needed again: keep memory bounded.
            st.visual_tokens = {node.image: st.visual_tokens[node.image] for node in prompt.nodes}
        return torch.stack([st.visual_tokens[node.image] for st, prompt in zip(states, prompts)
                            for node in prompt.nodes])  # (N, T, H)

    def _answer_tokens(self, answer: str) -> list[int]:
        """Token ids of ``answer`` + ``ANSWER_END``, encoded exactly as the SAP collator encodes targets."""
        ids = self._answer_ids.get(answer)
        if ids is None:
            ids = self._answer_ids[answer] = self.processor.encode_text(answer + ANSWER_END)
        return ids

    # ------------------------------------------------------------------ decoding
    def _score_answers(self, inputs: dict[str, torch.Tensor], prompts: list[NavPrompt]) -> list[dict[str, float]]:
        """P(answer) for every valid answer of every prompt, normalised per prompt."""
        out = self.model(**inputs, use_cache=True, logits_to_keep=1)
        first = out.logits[:, -1].float().log_softmax(-1)  # (B, V)
        prompt_mask = out.attention_mask if out.attention_mask is not None else inputs["attention_mask"]  # (B, L')
        cache = out.cache
        rows, answers, token_lists = [], [], []
        for r, prompt in enumerate(prompts):
            for answer in prompt.valid_actions:
                rows.append(r)
                answers.append(answer)
                token_lists.append(self._answer_tokens(answer))
        log_probs = [float(first[r, ids[0]]) for r, ids in zip(rows, token_lists)]
        step = self.config.continuation_batch_size
        for start in range(0, len(rows), step):
            chunk = range(start, min(start + step, len(rows)))
            width = max(len(token_lists[j]) for j in chunk) - 1
            if width == 0:
                continue
            ids = torch.full((len(chunk), width), int(self.processor.pad_token_id), dtype=torch.long)  # (C, A)
            mask = torch.zeros((len(chunk), width), dtype=torch.long)  # (C, A)
            for c, j in enumerate(chunk):
                feed = token_lists[j][:-1]  # the last token is predicted, never fed
                ids[c, :len(feed)] = torch.tensor(feed, dtype=torch.long)
                mask[c, :len(feed)] = 1
            row_index = torch.tensor([rows[j] for j in chunk], device=self.device)
            ids, mask = ids.to(self.device), mask.to(self.device)
            cont = self.model(
                input_ids=ids,
                attention_mask=torch.cat([prompt_mask[row_index], mask], dim=1),  # (C, L' + A)
                cache=_select_rows(cache, row_index),
                use_cache=True,
            )
            step_logp = cont.logits.float().log_softmax(-1)  # (C, A, V)
            for c, j in enumerate(chunk):
                targets = token_lists[j][1:]
                positions = torch.arange(len(targets), device=self.device)
                log_probs[j] += float(step_logp[c, positions, torch.tensor(targets, device=self.device)].sum())
        result: list[dict[str, float]] = [{} for _ in prompts]
        for r in range(len(prompts)):
            members = [j for j in range(len(rows)) if rows[j] == r]
            normalised = torch.tensor([log_probs[j] for j in members], dtype=torch.float64).softmax(0)
            result[r] = {answers[j]: float(p) for j, p in zip(members, normalised)}
        return result

    def _generate(self, inputs: dict[str, torch.Tensor], prompts: list[NavPrompt]) -> list[str]:
        """Greedy generation + parsing; unparseable or invalid answers become stop (the authors' rule)."""
        generated = self.model.generate(
            **inputs,
            max_new_tokens=self.config.max_new_tokens,
            do_sample=False,
            eos_token_id=self._end_id,
            pad_token_id=int(self.processor.pad_token_id),
        )
        new_tokens = generated[:, inputs["input_ids"].shape[1]:]  # (B, new)
        choices = []
        for prompt, tokens in zip(prompts, new_tokens):
            text = self.tokenizer.decode(tokens.tolist(), skip_special_tokens=False)
            index = valid_answer_index(text, prompt.valid_targets)
            target = None if index is None else prompt.valid_targets[index]
            choices.append(prompt.answer_text(target, with_end=False))
        return choices


def _select_rows(cache: DynamicCache, rows: torch.Tensor) -> DynamicCache:
    """A new cache holding batch rows ``rows`` of ``cache`` (repeats allowed); ``cache`` is untouched."""
    selected = DynamicCache()
    for layer_idx, layer in enumerate(cache.layers):
        selected.update(layer.keys.index_select(0, rows), layer.values.index_select(0, rows), layer_idx)
    return selected


__all__ = ["TagaVLMAgent", "TagaVLMAgentConfig", "AgentStats", "load_agent_config", "STOP_KEY"]
