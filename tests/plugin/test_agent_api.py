"""The agent contract: Action invariants and the single-episode conveniences."""
import pytest

from tagavlm_plugin.agent_api import Action, Episode, NavAgent


def test_action_invariants():
    assert Action.stop_here().target is None
    assert Action.move(["a", "b"]).target == "b"
    with pytest.raises(ValueError, match="stop action has no path"):
        Action(stop=True, path=["a"])
    with pytest.raises(ValueError, match="non-empty path"):
        Action(stop=False, path=[])


class _Recorder(NavAgent):
    name = "recorder"

    def reset_batch(self, episodes):
        self.episodes = list(episodes)

    def act_batch(self, observations, indices=None):
        return [Action.move([obs["candidate"][0]["viewpointId"]]) for obs in observations]


def test_single_episode_helpers_route_to_batch_methods():
    agent = _Recorder()
    ep = Episode(instr_id="1_0", scan="s", start_viewpoint="a", heading=0.0, instruction="go")
    agent.reset(ep)
    assert agent.episodes == [ep]
    assert agent.act({"candidate": [{"viewpointId": "b"}]}).path == ["b"]
