"""``tagavlm eval`` records an agent's compatibility profile and every switch in run.json and metrics.json."""
from __future__ import annotations

import json

from harness_adapters.builtin.agents import register_agent
from harness_adapters.builtin.baselines import StopAgent
from harness_adapters.builtin.evaluate import EvalConfig, run_evaluation
from tagavlm_plugin.agent import PROFILES, TagaVLMAgentConfig
from tagavlm_plugin.config_utils import from_dict
from tests.adapters.builtin_world import write_world

AGENT = "stop_with_fidelity_for_test"


class ReportingStop(StopAgent):
    """Stops at once and reports the profile its agent_options resolve to (as TagaVLMAgent does)."""

    def __init__(self, options: dict) -> None:
        super().__init__()
        self.config = from_dict(TagaVLMAgentConfig, options, "agent_options")

    def fidelity_report(self) -> dict:
        return self.config.fidelity_report()


register_agent(AGENT, lambda cfg, env: ReportingStop(dict(cfg.agent_options)), overwrite=True)


def test_eval_writes_the_resolved_profile(tmp_path):
    world = write_world(tmp_path / "data", n_paths=2)
    out = tmp_path / "run"
    options = {"compat": "authors", "fidelity": {"node_order": "visit"}}
    run_evaluation(EvalConfig(agent=AGENT, split="val_tiny", data_dir=world, output=out,
                              agent_options=options, progress=False))
    # no "grounding" entry on R2R: no episode grounds an object there
    expected = {"compat": "authors", **PROFILES["authors"], "node_order": "visit"}
    assert json.loads((out / "metrics.json").read_text())["fidelity"] == expected
    assert json.loads((out / "run.json").read_text())["fidelity"] == expected


def test_agents_without_a_profile_record_none(tmp_path):
    world = write_world(tmp_path / "data", n_paths=2)
    out = tmp_path / "run"
    run_evaluation(EvalConfig(agent="stop", split="val_tiny", data_dir=world, output=out, progress=False))
    assert "fidelity" not in json.loads((out / "metrics.json").read_text())
    assert "fidelity" not in json.loads((out / "run.json").read_text())
