"""Decoders are a registry (``tagavlm_plugin.decoding``): a new one is one registered class, and the
answer scorer's two paths (KV-cache continuations for the agent, teacher-forced rows for
``tagavlm decisions``) give the same log-probabilities on any dtype."""
from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from harness_adapters.demo.pipeline import torch_threads
from harness_adapters.duet import TagaVLMDuetAgent
from tagavlm_plugin.agent import TagaVLMAgent, TagaVLMAgentConfig
from tagavlm_plugin.agent_api import Episode
from tagavlm_plugin.config_utils import ConfigError, from_dict
from tagavlm_plugin.decoding import (
    AnswerScorer,
    ConstrainedDecoder,
    Decoder,
    decoder_class,
    decoder_names,
    register_decoder,
    unregister_decoder,
)
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config, tiny_tokenizer
from tagavlm_plugin.prompt import ANSWER_END, build_prompt
from tests.adapters.fake_duet_env import FakeDuetEnv
from tests.plugin.test_agent import RandomImageStore

TOY = "first_node_for_test"


@pytest.fixture(scope="module", autouse=True)
def single_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).eval()


@pytest.fixture()
def toy_decoder():
    """A decoder that always walks to the highest-numbered node it may go to (stop when none)."""

    @register_decoder
    class LastNode(Decoder):
        name = TOY

        def __init__(self, context):
            super().__init__(context)
            self.targets = []

        def decide(self, inputs, prompts):
            choices = []
            for prompt in prompts:
                targets = [t for t in prompt.valid_targets.values() if t is not None]
                self.targets.append(targets[-1] if targets else None)
                choices.append(prompt.answer_text(self.targets[-1], with_end=False))
            return choices, [None] * len(prompts)

    yield LastNode
    unregister_decoder(TOY)


def _agent(model, **options) -> TagaVLMAgent:
    return TagaVLMAgent(from_dict(TagaVLMAgentConfig, options), model, tiny_tokenizer(), RandomImageStore())


def test_builtin_decoders_are_registered():
    assert decoder_names()[:2] == ["constrained", "generate"]
    assert decoder_class("constrained").scores_answers and not decoder_class("generate").scores_answers
    with pytest.raises(KeyError, match="no decoder 'beam' .*constrained"):
        decoder_class("beam")


def test_a_registered_toy_decoder_drives_the_agent(model, toy_decoder):
    assert TOY in decoder_names()
    agent = _agent(model, decode=TOY, budget_fallback="authors", max_decisions=3)
    assert isinstance(agent.decoder, toy_decoder)
    env = FakeDuetEnv(batch_size=1, n_episodes=1)
    duet = TagaVLMDuetAgent(SimpleNamespace(max_action_len=3), env, agent=agent)
    env.reset_epoch()
    (result,) = duet.rollout()
    trajectory, chosen = result["path"], agent.decoder.targets
    assert len(chosen) == agent.stats.decisions == 3 and None not in chosen
    assert [hops[-1] for hops in trajectory[1:3]] == chosen[:2]  # each move ends where the decoder chose
    assert trajectory[-1][-1] == trajectory[0][0]  # the last decision: the authors' fall-back to the start
    assert agent.fidelity_report()["decode"] == TOY


def test_registry_refusals_name_the_problem(model, toy_decoder):
    with pytest.raises(ConfigError, match=rf"budget_fallback: 'best_scored' .*decode: {TOY}.*\['constrained'\]"):
        from_dict(TagaVLMAgentConfig, {"decode": TOY, "budget_fallback": "best_scored"})
    with pytest.raises(ConfigError, match=r"decode: 'beam' is not one of \['constrained', 'generate', "):
        from_dict(TagaVLMAgentConfig, {"decode": "beam"})

    class Other(Decoder):
        name = TOY

        def decide(self, inputs, prompts):
            raise AssertionError

    with pytest.raises(ValueError, match="already registered"):
        register_decoder(Other)
    with pytest.raises(ValueError, match="non-empty string"):
        register_decoder(type("Nameless", (Decoder,), {"decide": lambda self, i, p: None}))


def _first_prompt(agent):
    env = FakeDuetEnv(batch_size=1, n_episodes=1)
    ob = env.reset()[0]
    agent.reset(Episode(ob["instr_id"], ob["scan"], ob["viewpoint"], ob["heading"], ob["instruction"]))
    st = agent._observe(agent._states[0], ob)
    prompt = build_prompt(st.episode.instruction, st.topo_map)
    return st, prompt


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_the_scorer_paths_agree(model, dtype):
    agent = _agent(model, dtype=dtype)
    st, prompt = _first_prompt(agent)
    scorer = AnswerScorer(agent.model, pad_id=int(agent.processor.pad_token_id))
    with torch.inference_mode():
        inputs = agent._model_inputs([st], [prompt])
        answers = list(prompt.valid_actions)
        tokens = [agent._answer_tokens(a) for a in answers]
        cached = scorer.score_continuations(inputs, [tokens])[0]
        prompt_ids = agent.processor.encode_text(prompt.text)
        forced = []
        for ids in tokens:
            row = torch.tensor([prompt_ids + ids])  # (1, L + A)
            labels = torch.full_like(row, -100)
            labels[0, -len(ids):] = torch.tensor(ids)
            forced += scorer.score_teacher_forced(
                {"input_ids": row, "attention_mask": torch.ones_like(row),
                 "image_features": inputs["image_features"], "node_distances": inputs["node_distances"]},
                labels, len(ids))
    tolerance = 1e-4 if dtype == "float32" else 0.5
    assert all(isinstance(x, float) for x in cached + forced)
    assert cached == pytest.approx(forced, abs=tolerance)
    assert all(t[-1] == tokens[0][-1] for t in tokens)  # every answer closed by ANSWER_END
    assert agent.processor.encode_text(ANSWER_END)[-1] == tokens[0][-1]


def test_score_answers_is_the_constrained_decoders_whatever_the_agent_decodes(model):
    generating = _agent(model, decode="generate", budget_fallback="authors")
    scoring = _agent(model)
    assert isinstance(scoring.decoder, ConstrainedDecoder)
    st_g, prompt = _first_prompt(generating)
    st_s, _ = _first_prompt(scoring)
    with torch.inference_mode():
        a = generating._score_answers(generating._model_inputs([st_g], [prompt]), [prompt])[0]
        b = scoring._score_answers(scoring._model_inputs([st_s], [prompt]), [prompt])[0]
    assert a == b and sum(a.values()) == pytest.approx(1.0)
