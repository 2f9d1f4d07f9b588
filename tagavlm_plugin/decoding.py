"""How TagaVLM turns a prompt into an answer: decoders registered by name, and the answer scorer.

A decoder is one class registered with :func:`register_decoder` (as attention functions are
registered with transformers): ``TagaVLMAgentConfig.decode`` names it, the config validates the
name against :func:`decoder_names`, and the agent builds it once with a :class:`DecodingContext`
and calls :meth:`Decoder.decide` per batch of prompts. Two are built in:

* ``constrained`` (:class:`ConstrainedDecoder`): every valid answer (``<stop>`` and
  ``<node>i</node>`` of the action space, each closed by ``<|im_end|>``) scored by
  :class:`AnswerScorer`, a softmax over them, the most probable taken; it gives a probability per
  action (``scores_answers``), which the ``best_scored`` budget fall-back needs. The agent's
  REVERIE grounding step scores its ``<obj>k</obj>`` answers with the same class
  (:meth:`ConstrainedDecoder.probabilities` takes any prompt with ``valid_actions``), whatever
  ``decode`` the navigation uses.
* ``generate`` (:class:`GenerateDecoder`): greedy generation, then parsing (``answer_parsing``:
  ours or the authors' rule); anything unparseable or outside the action space is stop.

A new strategy (beam search, sampling, a calibrated scorer) is one subclass of :class:`Decoder`
with a ``name``, decorated with ``@register_decoder``; nothing else changes.

:class:`AnswerScorer` is the one answer scorer: the log-probability of an answer is the sum of its
tokens' log-probabilities after the prompt, over the first ``vocab_limit`` logits, on whatever
device and dtype the model has. ``score_continuations`` is the agent's path (one prompt forward with
a KV cache, then batched continuations on copies of it); ``score_teacher_forced`` scores rows that
already hold prompt + answer (``tagavlm decisions``, on SAP batches).
"""
from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import torch
from transformers import DynamicCache

from .prompt import NavPrompt, parse_answer_authors, valid_answer_index


class AnswerPrompt(Protocol):
    """What the constrained scorer needs of a prompt: its valid answers (a navigation
    :class:`~tagavlm_plugin.prompt.NavPrompt` or a ``grounding.GroundingPrompt``)."""

    @property
    def valid_actions(self) -> dict[str, Any]:
        """Answer string (without ``<|im_end|>``) -> what it names."""


@dataclass
class DecodingContext:
    """What a decoder may use; built once per agent."""

    model: Any
    tokenizer: Any
    processor: Any
    device: torch.device
    vocab_limit: int
    """Answers are read from ``logits[..., :vocab_limit]`` (``vocabulary: tokenizer`` truncates)."""
    end_id: int
    """``<|im_end|>``, which closes every answer."""
    pad_id: int
    suppressed: Sequence[int]
    """Ids generation may never produce (``TagaVLMAgent._suppressed_token_ids``)."""
    answer_tokens: Callable[[str], list[int]]
    """Token ids of an answer + ``<|im_end|>``, encoded as the SAP collator encodes targets."""
    continuation_batch_size: int = 64
    max_new_tokens: int = 16
    answer_parsing: str = "ours"


class Decoder(abc.ABC):
    """One decoding strategy. Subclasses set ``name`` and implement :meth:`decide`."""

    name: ClassVar[str]
    scores_answers: ClassVar[bool] = False
    """True when :meth:`decide` returns a probability per valid answer (the ``best_scored`` fall-back
    needs them)."""

    def __init__(self, context: DecodingContext) -> None:
        self.context = context

    @abc.abstractmethod
    def decide(self, inputs: dict[str, Any], prompts: Sequence[NavPrompt]
               ) -> tuple[list[str], list[dict[str, float] | None]]:
        """The chosen answer of each prompt (a key of its ``valid_actions``) and, when the decoder
        scores answers, ``{answer: probability}`` over the valid answers (else ``None``)."""


_DECODERS: dict[str, type[Decoder]] = {}


def register_decoder(cls: type[Decoder]) -> type[Decoder]:
    """Class decorator: make ``cls`` selectable as ``decode: <cls.name>``; a name is registered once."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise ValueError(f"decoder {cls.__name__} needs a non-empty string `name`")
    if not (isinstance(cls, type) and issubclass(cls, Decoder)):
        raise TypeError(f"{cls!r} is not a Decoder subclass")
    if _DECODERS.get(name, cls) is not cls:
        raise ValueError(f"decoder {name!r} is already registered ({_DECODERS[name].__name__})")
    _DECODERS[name] = cls
    return cls


def unregister_decoder(name: str) -> None:
    """Remove a registered decoder (tests)."""
    _DECODERS.pop(name, None)


def decoder_names() -> list[str]:
    """Registered decoder names, in registration order (``constrained``, ``generate``, ...)."""
    return list(_DECODERS)


def decoder_class(name: str) -> type[Decoder]:
    """The decoder registered as ``name``; ``KeyError`` naming the registered ones otherwise."""
    try:
        return _DECODERS[name]
    except (KeyError, TypeError):
        raise KeyError(f"no decoder {name!r} (registered: {decoder_names()})") from None


def _select_rows(cache: DynamicCache, rows: torch.Tensor) -> DynamicCache:
    """A new cache holding batch rows ``rows`` of ``cache`` (repeats allowed); ``cache`` is untouched."""
    selected = DynamicCache()
    for layer_idx, layer in enumerate(cache.layers):
        selected.update(layer.keys.index_select(0, rows), layer.values.index_select(0, rows), layer_idx)
    return selected


class AnswerScorer:
    """Summed log-probability of answers after prompts (see the module docstring)."""

    def __init__(self, model: Any, vocab_limit: int | None = None, pad_id: int = 0,
                 continuation_batch_size: int = 64) -> None:
        self.model = model
        self.vocab_limit = vocab_limit
        self.pad_id = pad_id
        self.continuation_batch_size = continuation_batch_size

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def log_softmax(self, logits: torch.Tensor) -> torch.Tensor:
        """Log-probabilities over the answer vocabulary, in float32 whatever the model's dtype."""
        return logits[..., :self.vocab_limit].float().log_softmax(-1)

    def score_continuations(self, inputs: dict[str, Any], answers: Sequence[Sequence[list[int]]]) -> list[list[float]]:
        """``log P(answer | prompt)`` for the token lists ``answers[r]`` of every prompt row ``r`` of
        ``inputs``: one forward of the prompts with a KV cache, then the answers' remaining tokens
        in continuations of ``continuation_batch_size`` rows on copies of it."""
        device = self.device
        out = self.model(**inputs, use_cache=True, logits_to_keep=1)
        first = self.log_softmax(out.logits[:, -1, :])  # (B, V)
        prompt_mask = out.attention_mask if out.attention_mask is not None else inputs["attention_mask"]  # (B, L')
        cache = out.cache
        rows = [r for r, row in enumerate(answers) for _ in row]
        token_lists = [ids for row in answers for ids in row]
        log_probs = [float(first[r, ids[0]]) for r, ids in zip(rows, token_lists)]
        step = self.continuation_batch_size
        for start in range(0, len(rows), step):
            chunk = range(start, min(start + step, len(rows)))
            width = max(len(token_lists[j]) for j in chunk) - 1
            if width == 0:
                continue
            ids = torch.full((len(chunk), width), int(self.pad_id), dtype=torch.long)  # (C, A)
            mask = torch.zeros((len(chunk), width), dtype=torch.long)  # (C, A)
            for c, j in enumerate(chunk):
                feed = token_lists[j][:-1]  # the last token is predicted, never fed
                ids[c, :len(feed)] = torch.tensor(feed, dtype=torch.long)
                mask[c, :len(feed)] = 1
            row_index = torch.tensor([rows[j] for j in chunk], device=device)
            ids, mask = ids.to(device), mask.to(device)
            cont = self.model(
                input_ids=ids,
                attention_mask=torch.cat([prompt_mask[row_index], mask], dim=1),  # (C, L' + A)
                cache=_select_rows(cache, row_index),
                use_cache=True,
                star_prompt_length=inputs.get("star_prompt_length"),  # the continuation is generated text
            )
            step_logp = self.log_softmax(cont.logits)  # (C, A, V)
            for c, j in enumerate(chunk):
                targets = token_lists[j][1:]
                positions = torch.arange(len(targets), device=device)
                log_probs[j] += float(step_logp[c, positions, torch.tensor(targets, device=device)].sum())
        out_rows: list[list[float]] = [[] for _ in answers]
        for r, lp in zip(rows, log_probs):
            out_rows[r].append(lp)
        return out_rows

    def score_teacher_forced(self, inputs: dict[str, Any], labels: torch.Tensor, answer_width: int) -> list[float]:
        """``log P(answer | prompt)`` of rows that hold prompt + answer: ``labels`` (B, L) are the answer
        tokens in the last ``answer_width`` positions (negative elsewhere)."""
        logits = self.model(**inputs, logits_to_keep=answer_width + 1).logits[:, :-1, :]  # (B, W, V)
        log_probs = self.log_softmax(logits)
        targets = labels[:, -answer_width:].to(log_probs.device)  # (B, W)
        mask = targets >= 0
        picked = log_probs.gather(-1, targets.clamp(min=0).unsqueeze(-1)).squeeze(-1)  # (B, W)
        return (picked * mask).sum(-1).tolist()


@register_decoder
class ConstrainedDecoder(Decoder):
    """Score every valid answer; take the most probable (first max wins: stop, then node order)."""

    name = "constrained"
    scores_answers = True

    def __init__(self, context: DecodingContext) -> None:
        super().__init__(context)
        self.scorer = AnswerScorer(context.model, context.vocab_limit, context.pad_id,
                                   context.continuation_batch_size)

    def probabilities(self, inputs: dict[str, Any], prompts: Sequence[AnswerPrompt]) -> list[dict[str, float]]:
        """P(answer) for every valid answer of every prompt, normalised per prompt."""
        return self.answer_probabilities(inputs, [list(prompt.valid_actions) for prompt in prompts])

    def answer_probabilities(self, inputs: dict[str, Any], answers: Sequence[Sequence[str]]
                             ) -> list[dict[str, float]]:
        """P(answer) for the answer strings ``answers[r]`` (each closed by ``<|im_end|>`` when scored)
        after prompt row ``r`` of ``inputs``: a softmax of their summed token log-probabilities."""
        tokens = [[self.context.answer_tokens(a) for a in row] for row in answers]
        log_probs = self.scorer.score_continuations(inputs, tokens)
        result = []
        for row, lps in zip(answers, log_probs):
            normalised = torch.tensor(lps, dtype=torch.float64).softmax(0)
            result.append({a: float(p) for a, p in zip(row, normalised)})
        return result

    def decide(self, inputs: dict[str, Any], prompts: Sequence[NavPrompt]
               ) -> tuple[list[str], list[dict[str, float] | None]]:
        probabilities = self.probabilities(inputs, prompts)
        return [max(p, key=p.get) for p in probabilities], list(probabilities)


@register_decoder
class GenerateDecoder(Decoder):
    """Greedy generation + parsing; unparseable or invalid answers become stop (the authors' rule).

    ``context.suppressed`` ids are masked at every step, so ``<image>`` (which the next step would
    read as a placeholder) and other specials outside the answers are never produced.
    """

    name = "generate"

    def decide(self, inputs: dict[str, Any], prompts: Sequence[NavPrompt]
               ) -> tuple[list[str], list[dict[str, float] | None]]:
        ctx = self.context
        generated = ctx.model.generate(
            **inputs,
            max_new_tokens=ctx.max_new_tokens,
            do_sample=False,
            eos_token_id=ctx.end_id,
            pad_token_id=ctx.pad_id,
            suppress_tokens=list(ctx.suppressed) or None,
        )
        new_tokens = generated[:, inputs["input_ids"].shape[1]:]  # (B, new)
        choices = []
        for prompt, tokens in zip(prompts, new_tokens):
            text = ctx.tokenizer.decode(tokens.tolist(), skip_special_tokens=False)
            if ctx.answer_parsing == "authors":
                index: int | None = parse_answer_authors(text, len(prompt.nodes))
                index = index if index in prompt.valid_targets else None  # the node stood on -> stop
            else:
                index = valid_answer_index(text, prompt.valid_targets)
            target = None if index is None else prompt.valid_targets[index]
            choices.append(prompt.answer_text(target, with_end=False))
        return choices, [None] * len(prompts)


__all__ = ["AnswerPrompt", "AnswerScorer", "ConstrainedDecoder", "Decoder", "DecodingContext", "GenerateDecoder",
           "decoder_class", "decoder_names", "register_decoder", "unregister_decoder"]
