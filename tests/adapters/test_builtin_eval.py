"""``tagavlm eval``: output folder, config errors naming fields, resume (including a killed subprocess)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from harness_adapters.builtin.agents import register_agent
from harness_adapters.builtin.baselines import ShortestAgent
from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.builtin.episodes import load_episodes
from harness_adapters.builtin.evaluate import EvalConfig, read_results, read_results_file, run_evaluation
from harness_adapters.builtin.metrics import DUET_KEYS, OFFICIAL_KEYS
from harness_adapters.builtin.submission import validate_submission_file
from harness_adapters.cli import main
from tagavlm_plugin.config_utils import ConfigError
from tests.adapters.builtin_world import write_world

REPO_ROOT = Path(__file__).resolve().parents[2]
KILL_AFTER_LINES = 8
SLOW_AGENT = "slow_shortest_for_test"
DELAY_S = 0.02
"""Sleep per decision of the slow agent: the killed run takes seconds, not milliseconds."""


def _slow_shortest(cfg, env):
    """Shortest agent that sleeps ``agent_options.delay_s`` per decision (to be killed mid-run)."""
    agent = ShortestAgent(env.shortest_paths)
    delay = float(cfg.agent_options.get("delay_s", 0.0))
    act = agent.act_batch

    def slow_act(observations, indices=None):
        time.sleep(delay)
        return act(observations, indices)

    agent.act_batch = slow_act
    return agent


register_agent(SLOW_AGENT, _slow_shortest, overwrite=True)


@pytest.fixture()
def world(tmp_path):
    return write_world(tmp_path / "data", n_paths=20)


def _eval(world, out, *extra):
    return main(["eval", "--split", "val_tiny", "--data-dir", str(world), "--output", str(out), "--no-progress",
                 *extra])


def test_cli_writes_output_folder(world, tmp_path, capsys):
    out = tmp_path / "run"
    assert _eval(world, out, "--agent", "shortest") == 0
    printed = capsys.readouterr().out
    assert "agent shortest | split val_tiny | episodes 60" in printed and "official:" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(DUET_KEYS) <= set(metrics) and tuple(metrics["official"]) == OFFICIAL_KEYS
    assert metrics["sr"] == 100.0 and metrics["spl"] == 100.0 and metrics["official"]["spl"] == 1.0
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 60
    first = json.loads(lines[0])
    assert {"instr_id", "trajectory", "submission", "metrics", "official"} <= set(first)
    assert first["metrics"]["success"] == 1.0
    conn = Connectivity(world)
    validate_submission_file(out / "submit_val_tiny.json", load_episodes(world, "val_tiny"), conn)
    run = json.loads((out / "run.json").read_text())
    assert run["agent"] == "shortest" and run["split"] == "val_tiny"


def test_split_without_ground_truth(world, tmp_path, capsys):
    out = tmp_path / "test_run"
    assert main(["eval", "--agent", "random", "--split", "test_tiny", "--data-dir", str(world), "--output",
                 str(out), "--no-progress"]) == 0
    assert "no ground truth" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics == {"agent": "random", "split": "test_tiny", "episodes": 60}
    assert len(json.loads((out / "submit_test_tiny.json").read_text())) == 60


def test_config_file_flags_and_set_precedence(world, tmp_path):
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(f"agent: stop\nsplit: val_tiny\ndata_dir: {world}\nbatch_size: 3\nmax_episodes: 5\n")
    out = tmp_path / "prec"
    assert main(["eval", "--config", str(cfg_file), "--agent", "random", "--set", "agent_options.max_moves=1",
                 "--set", "batch_size=2", "--output", str(out), "--no-progress"]) == 0
    run = json.loads((out / "run.json").read_text())
    assert (run["agent"], run["batch_size"], run["agent_options"], run["max_episodes"]) == (
        "random", 2, {"max_moves": 1}, 5)
    lines = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(lines) == 5 and all(len(line["trajectory"]) == 2 for line in lines)


@pytest.mark.parametrize("args, message", [
    (["--set", "batch_sz=3"], "unknown config key batch_sz"),
    (["--set", "batch_size=0"], "batch_size: must be >= 1"),
    (["--set", "max_decisions=two"], "max_decisions: expected an integer"),
    (["--set", "agent_options.speed=2", "--agent", "random"], "unknown config key agent_options.speed"),
    (["--agent", "nope"], "agent: unknown agent 'nope'"),
    (["--split", "val_nope"], "unknown split 'val_nope'"),
    (["--config", "missing.yaml"], "config file not found: missing.yaml"),
])
def test_config_errors_name_the_field(world, tmp_path, capsys, args, message):
    assert _eval(world, tmp_path / "err", *args) == 2
    err = capsys.readouterr().err
    assert err.startswith("tagavlm eval: error:") and message in err


def test_missing_data_dir(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("TAGAVLM_DATA_DIR", raising=False)
    with pytest.raises(ConfigError, match="data_dir: not set"):
        run_evaluation(EvalConfig(output=tmp_path / "o"))
    assert main(["eval", "--data-dir", str(tmp_path / "nowhere"), "--output", str(tmp_path / "o")]) == 2
    assert f"data_dir: {tmp_path / 'nowhere' / 'r2r'} not found" in capsys.readouterr().err


def test_resume_skips_finished_and_refuses_other_runs(world, tmp_path):
    out = tmp_path / "resume"
    full = run_evaluation(EvalConfig(agent="random", split="val_tiny", data_dir=world, output=out, progress=False))
    assert (full.episodes, full.newly_run) == (60, 60)
    complete = (out / "results.jsonl").read_text()
    lines = complete.splitlines(keepends=True)
    (out / "results.jsonl").write_text("".join(lines[:10]))  # as if stopped after 10 episodes
    resumed = run_evaluation(EvalConfig(agent="random", split="val_tiny", data_dir=world, output=out, progress=False))
    assert (resumed.episodes, resumed.newly_run) == (60, 50) and resumed.metrics == full.metrics
    again = run_evaluation(EvalConfig(agent="random", split="val_tiny", data_dir=world, output=out, progress=False))
    assert again.newly_run == 0 and again.metrics == full.metrics
    assert (out / "results.jsonl").read_text() == complete
    with pytest.raises(ConfigError, match=r"holds a different run \(agent: folder has 'random', this run has 'stop'"):
        run_evaluation(EvalConfig(agent="stop", split="val_tiny", data_dir=world, output=out, progress=False))
    with pytest.raises(ConfigError, match="seed: folder has 0, this run has 1"):
        run_evaluation(EvalConfig(agent="random", split="val_tiny", data_dir=world, output=out, seed=1, progress=False))
    metrics_before = (out / "metrics.json").read_bytes()
    with pytest.raises(ConfigError, match="fingerprint.max_episodes: folder has None, this run has 10"):
        run_evaluation(EvalConfig(agent="random", split="val_tiny", data_dir=world, output=out, max_episodes=10,
                                  progress=False))
    assert (out / "metrics.json").read_bytes() == metrics_before  # not overwritten with a 10-episode version


def test_read_results_drops_truncated_tail(tmp_path):
    path = tmp_path / "results.jsonl"
    path.write_text('{"instr_id": "1_0"}\n{"instr_id": "1_1"}\n{"instr_id": "1_')
    assert list(read_results(path)) == ["1_0", "1_1"]
    assert path.read_text() == '{"instr_id": "1_0"}\n{"instr_id": "1_1"}\n'
    path.write_text('{"instr_id": "1_0"}\n{"instr_id": "1_1"}')  # complete record, newline lost
    assert list(read_results(path)) == ["1_0", "1_1"] and path.read_text().endswith("}\n")
    path.write_text('{"instr_id": "1_0"}\nnot json\n{"instr_id": "1_1"}\n[1]\n{"instr_id": "1_2"}\n')
    found = read_results_file(path)  # corrupt lines in the middle: moved aside, the good records kept
    assert list(found.done) == ["1_0", "1_1", "1_2"] and found.rejected == 2
    assert path.read_text() == '{"instr_id": "1_0"}\n{"instr_id": "1_1"}\n{"instr_id": "1_2"}\n'
    assert (tmp_path / "results.rejected.jsonl").read_text() == "not json\n[1]\n"
    path.write_text('{"instr_id": "9_9"}\n')
    with pytest.raises(ValueError, match="instr_id '9_9' is not an episode of this run"):
        read_results(path, {"1_0"})


def test_kill_mid_run_then_resume(world, tmp_path):
    """A real subprocess is SIGKILLed mid-run; the resumed run loses and duplicates nothing."""
    out = tmp_path / "killed"
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO_ROOT)!r})
        from tests.adapters import test_builtin_eval  # registers {SLOW_AGENT}
        from harness_adapters.cli import main
        sys.exit(main(sys.argv[1:]))
    """)
    cmd = [sys.executable, "-c", script, "eval", "--agent", SLOW_AGENT, "--split", "val_tiny", "--data-dir",
           str(world), "--output", str(out), "--no-progress", "--set", "batch_size=1",
           "--set", f"agent_options.delay_s={DELAY_S}"]
    proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    results = out / "results.jsonl"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            if results.is_file() and results.read_text().count("\n") >= KILL_AFTER_LINES:
                break
            if proc.poll() is not None:
                pytest.fail(f"eval exited early: {proc.communicate()[1].decode()[-2000:]}")
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    finished = results.read_text().count("\n")
    assert KILL_AFTER_LINES <= finished < 60
    with results.open("a") as fh:  # what a kill in the middle of a write leaves behind
        fh.write('{"instr_id": "19_2", "scan": "gr')
    # Same run identity (agent, options); a different batch size does not change results.
    resumed = run_evaluation(EvalConfig(agent=SLOW_AGENT, split="val_tiny", data_dir=world, output=out,
                                        batch_size=6, agent_options={"delay_s": DELAY_S}, progress=False))
    assert resumed.newly_run == 60 - finished
    lines = [json.loads(line) for line in results.read_text().splitlines()]
    ids = [line["instr_id"] for line in lines]
    assert len(ids) == len(set(ids)) == 60
    reference = run_evaluation(EvalConfig(agent="shortest", split="val_tiny", data_dir=world,
                                          output=tmp_path / "reference", progress=False))
    assert {k: v for k, v in resumed.metrics.items() if k != "agent"} == \
           {k: v for k, v in reference.metrics.items() if k != "agent"}


@pytest.mark.parametrize("path", sorted((REPO_ROOT / "eval_configs").glob("baseline_*.yaml")), ids=lambda p: p.name)
def test_shipped_baseline_configs_load_and_name_their_command(path):
    from tagavlm_plugin.config_utils import load_config

    first = path.read_text().splitlines()[0]
    assert first.startswith("# tagavlm eval --config ") and f"eval_configs/{path.name}" in first
    cfg = load_config(EvalConfig, path)
    assert cfg.agent in {"shortest", "random", "stop"} and cfg.split in {"val_seen", "val_unseen"}


def _slow_eval_cmd(world, out, agent=SLOW_AGENT, delay_s=DELAY_S, batch_size=1):
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO_ROOT)!r})
        from tests.adapters import test_builtin_eval  # registers {SLOW_AGENT}
        from harness_adapters.cli import main
        sys.exit(main(sys.argv[1:]))
    """)
    # Only the slow agent takes delay_s: another agent's options are validated (and refused) before the lock.
    options = ["--set", f"agent_options.delay_s={delay_s}"] if agent == SLOW_AGENT else []
    return [sys.executable, "-c", script, "eval", "--agent", agent, "--split", "val_tiny", "--data-dir",
            str(world), "--output", str(out), "--no-progress", "--set", f"batch_size={batch_size}", *options]


def _wait_for_lines(proc, results: Path, lines: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if results.is_file() and results.read_text().count("\n") >= lines:
            return
        if proc.poll() is not None:
            pytest.fail(f"eval exited early: {proc.communicate()[1].decode()[-2000:]}")
        time.sleep(0.01)
    pytest.fail(f"eval wrote fewer than {lines} lines in {timeout_s} s")


def test_second_process_into_the_same_folder_is_refused(world, tmp_path):
    """Two processes, one output folder: the second (same or another agent) stops at once naming the PID."""
    from tests.reliability.fuzzing import expect_refusal

    out = tmp_path / "shared"
    holder_delay_s = 0.1  # the holder must outlive the three refused attempts
    proc = subprocess.Popen(_slow_eval_cmd(world, out, delay_s=holder_delay_s), cwd=REPO_ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _wait_for_lines(proc, out / "results.jsonl", 1)
        for agent in (SLOW_AGENT, "random"):
            second = subprocess.run(_slow_eval_cmd(world, out, agent=agent, delay_s=holder_delay_s), cwd=REPO_ROOT,
                                    capture_output=True, text=True, timeout=120)
            assert second.returncode == 2, second.stderr
            assert f"is in use by another tagavlm process (PID {proc.pid})" in second.stderr
            assert "Traceback" not in second.stderr
        expect_refusal(["eval", "--agent", "stop", "--split", "val_tiny", "--data-dir", str(world), "--output",
                        str(out), "--no-progress"], names=[str(out), f"PID {proc.pid}"], protect=[world])
        assert proc.poll() is None, "the holder finished before the refused attempts: nothing was tested"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    # The killed holder's lock is gone with it: the same run resumes, with each episode exactly once.
    resumed = run_evaluation(EvalConfig(agent=SLOW_AGENT, split="val_tiny", data_dir=world, output=out, batch_size=60,
                                        agent_options={"delay_s": holder_delay_s}, progress=False))
    ids = [json.loads(line)["instr_id"] for line in (out / "results.jsonl").read_text().splitlines()]
    assert resumed.episodes == 60 and len(ids) == len(set(ids)) == 60


KILL_POINTS = 3
KILL_SEED = 15


def test_kill_at_random_points_then_resume_is_identical(world, tmp_path):
    """SIGKILL at 3 seeded random points (mid-write included), resume each time: byte-identical output."""
    import random

    rng = random.Random(KILL_SEED)
    reference = tmp_path / "reference"
    run_evaluation(EvalConfig(agent=SLOW_AGENT, split="val_tiny", data_dir=world, output=reference,
                              agent_options={"delay_s": DELAY_S}, progress=False))
    out = tmp_path / "killed"
    results = out / "results.jsonl"
    targets = sorted(rng.sample(range(2, 58), KILL_POINTS))
    for target in targets:
        proc = subprocess.Popen(_slow_eval_cmd(world, out), cwd=REPO_ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)
        try:
            _wait_for_lines(proc, results, target)
            time.sleep(rng.uniform(0.0, DELAY_S))  # anywhere inside the next decision or write
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        assert proc.returncode == -signal.SIGKILL
    final = subprocess.run(_slow_eval_cmd(world, out), cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stderr
    for name in ("results.jsonl", "metrics.json", "submit_val_tiny.json"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert f"wrote {out / 'results.jsonl'}" in final.stdout
