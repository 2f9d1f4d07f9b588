"""Per-decision latency of TagaVLMAgent, side by side: visual-token cache on/off, constrained
scoring vs. free generation (prints numbers, asserts nothing).

    .venv/bin/python benchmarks/agent_step.py [--episodes 6] [--steps 10] [--threads 1] [--device cpu]
    .venv/bin/python benchmarks/agent_step.py --quick    # 1 episode, 2 decisions, 1 replay: the code paths (CI)

Set-up: a small synthetic house world (rendered images, written to a temporary folder), a tiny
random TagaVLM (``presets.tiny_config``) and a tiny tokenizer trained on the prompts. An untrained
model stops at once, so the logit of stop's first distinguishing token is lowered while the
observation sequences are *recorded*: the agent explores for ``--steps`` decisions per episode.
Every variant then *replays* exactly those observations (teacher-forced: same prompts, same node
counts), so the rows differ only in how a decision is computed:

* ``constrained``: one prompt forward with KV cache + batched answer continuations;
* ``generate``: greedy generation of as many tokens as the longest valid answer has (what a
  trained model emits before ``<|im_end|>``; the random model never emits it), then parsing;
* ``cache`` on/off: visual tokens of each distinct node image encoded once per episode, or every
  node image re-encoded at every step;
* ``kernel``: the STAR attention (``star_sdpa``, the default, or ``star_flex``: FlexAttention, compiled
  on its first call, in the warm-up) for constrained decoding with the cache.

Latency is wall time of ``act()`` per decision (batch 1), including image loading and
preprocessing; variants are replayed round-robin ``--repeats`` times. The tiny model's language
part is small, so the vision share (what the cache saves)
is larger here than for the 0.5B/7B models, whose LLM dominates at long prompts.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

import torch  # noqa: E402

from harness_adapters.builtin.env import R2RBatchEnv  # noqa: E402
from harness_adapters.builtin.episodes import load_episodes, to_agent_episode  # noqa: E402
from harness_adapters.builtin.runner import run_episodes, strip_privileged  # noqa: E402
from harness_adapters.synthetic.world import WorldConfig, generate_world  # noqa: E402
from tagavlm_plugin.agent import TagaVLMAgent, TagaVLMAgentConfig  # noqa: E402
from tagavlm_plugin.agent_api import Action, Episode, NavAgent  # noqa: E402
from tagavlm_plugin.config_utils import from_dict  # noqa: E402
from tagavlm_plugin.image_stores import open_image_store  # noqa: E402
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration  # noqa: E402
from tagavlm_plugin.presets import tiny_config  # noqa: E402
from tagavlm_plugin.prompt import NODE_ANSWER_TEMPLATE, STOP_ANSWER, PromptConfig, default_system_prompt  # noqa: E402
from tagavlm_plugin.star_attention import STAR_FLEX, STAR_SDPA  # noqa: E402
from tagavlm_plugin.tokenization import train_tiny_tokenizer  # noqa: E402

TOKENIZER_VOCAB = 300
"""Tiny BPE vocabulary (below the tiny model's 320 ids)."""
STOP_PENALTY = 40.0
"""Logit removed from stop's first distinguishing token while recording, so episodes go on."""
MAX_PROMPT_NODES = 40
"""Largest node index the tokenizer's training text spells (answers up to ``<node>40</node>``)."""
QUICK = {"episodes": 1, "steps": 2, "repeats": 1}
"""``--quick``: every variant replayed once on one short episode."""


class _Recorder(NavAgent):
    """Passes decisions through and keeps every observation an episode saw (privileged keys removed)."""

    name = "recorder"

    def __init__(self, inner: TagaVLMAgent) -> None:
        self.inner = inner
        self.episodes: list[Episode] = []
        self.observations: list[list[dict]] = []

    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        self.episodes += list(episodes)
        self.observations += [[] for _ in episodes]
        self._offset = len(self.episodes) - len(episodes)
        self.inner.reset_batch(episodes)

    def act_batch(self, observations: Sequence[dict], indices: Sequence[int] | None = None) -> list[Action]:
        indices = list(range(len(observations))) if indices is None else list(indices)
        for ob, i in zip(observations, indices):
            self.observations[self._offset + i].append(dict(ob))
        return self.inner.act_batch(observations, indices)


@dataclass
class Row:
    decode: str
    cache: bool
    kernel: str
    latencies_ms: list[float]
    images_per_step: float
    vision_ms: float
    """Vision tower + image loading/preprocessing per step (``AgentStats.vision_seconds``)."""
    llm_ms: float
    """Prompt forward + continuations or generation per step (``AgentStats.model_seconds``)."""

    @property
    def mean(self) -> float:
        return statistics.fmean(self.latencies_ms)

    @property
    def median(self) -> float:
        return statistics.median(self.latencies_ms)


def set_kernel(model: TagaVLMForConditionalGeneration, kernel: str) -> None:
    """Switch the STAR attention of a built model: its layers and mask builder read the name at each forward."""
    model.language_model.config._attn_implementation = kernel


def record_longest_prompt(model: TagaVLMForConditionalGeneration, longest: list[int]) -> None:
    """Keep the longest sequence the language model sees in ``longest[0]`` (prompt forwards are the longest)."""
    def hook(module, args, kwargs):
        embeds = kwargs.get("inputs_embeds")
        if embeds is not None:
            longest[0] = max(longest[0], embeds.shape[1])

    model.language_model.register_forward_pre_hook(hook, with_kwargs=True)


def lower_stop(model: TagaVLMForConditionalGeneration, tokenizer) -> torch.utils.hooks.RemovableHandle:
    """Lower stop's first distinguishing logit by ``STOP_PENALTY`` (also used by ``gpu_check.py``'s agent section)."""
    stop_ids = tokenizer.encode(STOP_ANSWER, add_special_tokens=False)
    node_ids = tokenizer.encode("<node>", add_special_tokens=False)
    token = next(a for a, b in zip(stop_ids, node_ids) if a != b)

    def hook(module, args, output):
        output = output.clone()
        output[..., token] -= STOP_PENALTY
        return output

    return model.lm_head.register_forward_hook(hook)


def _replay(agent: TagaVLMAgent, episodes: list[Episode], observations: list[list[dict]]) -> list[float]:
    latencies = []
    for episode, obs in zip(episodes, observations):
        agent.reset(episode)
        for ob in obs:
            start = time.perf_counter()
            agent.act(ob)
            latencies.append((time.perf_counter() - start) * 1e3)
            # teacher forcing: the next observation is the recorded one, wherever this variant chose to go
            agent._states[0].expected_viewpoint = None
    return latencies


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=6, help="val_unseen episodes of the synthetic world")
    parser.add_argument("--steps", type=int, default=10, help="decisions recorded per episode")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1 = stable on shared machines)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=3, help="replays of every variant (round-robin)")
    parser.add_argument("--image-size", type=int, default=None,
                        help="vision input side (e.g. 384 with --patch-size 14: the real 27x27 patch grid "
                             "on the tiny widths); default the tiny 56 px")
    parser.add_argument("--patch-size", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="tiny run (seconds): " + ", ".join(
        f"--{key} {value}" for key, value in QUICK.items()) + ", the smallest world")
    args = parser.parse_args(argv)
    if args.quick:
        vars(args).update(QUICK)
    houses = {"seen_houses": 1, "unseen_houses": 1} if args.quick else {"seen_houses": 1, "unseen_houses": 2}
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        world = generate_world(Path(tmp) / "world", WorldConfig(**houses, train_paths_per_house=1,
                                                                val_paths_per_house=max(1, (args.episodes + 5) // 6)))
        store = open_image_store(world.image_store_config())
        texts = [default_system_prompt(PromptConfig()),
                 "historical observation current observation candidate observation "
                 + " ".join(NODE_ANSWER_TEMPLATE.format(index=i) for i in range(MAX_PROMPT_NODES + 1))]
        items = load_episodes(world.root, "val_unseen")[:args.episodes]
        texts += [item["instruction"] for item in items]
        tokenizer = train_tiny_tokenizer(texts, vocab_size=TOKENIZER_VOCAB)
        torch.manual_seed(0)
        vision = {k: v for k, v in (("image_size", args.image_size), ("patch_size", args.patch_size)) if v}
        model_config = tiny_config(star_init="normal", vision=vision)
        model = TagaVLMForConditionalGeneration(model_config).eval()
        longest_prompt, warm_up_s = [0], {}
        record_longest_prompt(model, longest_prompt)

        def agent(**options) -> TagaVLMAgent:
            cfg = from_dict(TagaVLMAgentConfig, {"device": args.device, "batch_size": 1,
                                                 "max_decisions": args.steps, **options})
            return TagaVLMAgent(cfg, model, tokenizer, store)

        handle = lower_stop(model, tokenizer)
        recorder = _Recorder(agent())
        env = R2RBatchEnv(world.root, "val_unseen", batch_size=1)
        run_episodes(env, recorder, items, max_decisions=args.steps)
        handle.remove()
        episodes = [to_agent_episode(item) for item in items]
        observations = [[strip_privileged(ob) for ob in obs] for obs in recorder.observations]
        steps = sum(len(obs) for obs in observations)
        longest_answer = max(len(tokenizer.encode(NODE_ANSWER_TEMPLATE.format(index=i) + "<|im_end|>",
                                                  add_special_tokens=False)) for i in range(MAX_PROMPT_NODES + 1))

        variants = [(decode, cache, STAR_SDPA) for decode in ("constrained", "generate") for cache in (True, False)]
        variants.append(("constrained", True, STAR_FLEX))
        for kernel in (STAR_SDPA, STAR_FLEX):  # warm-up (allocator, kernels; star_flex compiles here)
            set_kernel(model, kernel)
            started = time.perf_counter()
            _replay(agent(), episodes[:1], observations[:1])
            warm_up_s[kernel] = time.perf_counter() - started
        samples: dict[tuple[str, bool, str], list] = {v: [] for v in variants}
        for _ in range(args.repeats):  # round-robin, so drift on a shared machine hits every variant alike
            for decode, cache, kernel in variants:
                options = {"decode": decode, "visual_cache": cache}
                if decode == "generate":
                    options.update(budget_fallback="authors", max_new_tokens=longest_answer)
                set_kernel(model, kernel)
                a = agent(**options)
                latencies = _replay(a, episodes, observations)
                samples[(decode, cache, kernel)].append((latencies, a.stats))
        set_kernel(model, STAR_SDPA)
        rows = []
        for (decode, cache, kernel), runs in samples.items():
            latencies = [ms for lat, _ in runs for ms in lat]
            stats = [st for _, st in runs]
            decisions = sum(st.decisions for st in stats)
            rows.append(Row(decode, cache, kernel, latencies, sum(st.images_encoded for st in stats) / decisions,
                            1e3 * sum(st.vision_seconds for st in stats) / decisions,
                            1e3 * sum(st.model_seconds for st in stats) / decisions))

    nodes = [len(ob["candidate"]) for obs in observations for ob in obs]
    print(f"tiny TagaVLM ({model_config.vision_config.image_size} px images, {model_config.tokens_per_image} "
          f"visual tokens/node), {len(episodes)} episodes x {args.repeats} replays, "
          f"{steps} decisions (batch 1), device {args.device}, {args.threads} thread(s); "
          f"generate: {longest_answer} new tokens; mean candidates/step {statistics.fmean(nodes):.1f}")
    print(f"longest prompt {longest_prompt[0]} tokens; warm-up replay of episode 1: "
          + ", ".join(f"{kernel} {seconds:.1f} s" for kernel, seconds in warm_up_s.items()))
    base = next(r for r in rows if r.decode == "constrained" and r.cache and r.kernel == STAR_SDPA)
    print(f"{'decode':<12} {'visual cache':<13} {'kernel':<10} {'mean ms/step':>12} {'median':>8} {'vision ms':>10} "
          f"{'LLM ms':>8} {'images/step':>12} {'vs constrained+cache':>21}")
    for r in rows:
        print(f"{r.decode:<12} {'on' if r.cache else 'off':<13} {r.kernel:<10} {r.mean:>12.1f} {r.median:>8.1f} "
              f"{r.vision_ms:>10.1f} {r.llm_ms:>8.1f} {r.images_per_step:>12.1f} {r.mean / base.mean:>20.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
