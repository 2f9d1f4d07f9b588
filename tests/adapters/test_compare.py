"""``tagavlm compare``: the paired bootstrap against closed forms, McNemar's test, every input format
(our runs, DUET predictions, MapGPT saved cases, leaderboard submissions) and the refusals."""
from __future__ import annotations

import json
import math
from pathlib import Path
from statistics import NormalDist

import numpy as np
import pytest

from harness_adapters.analysis.compare import (
    MCNEMAR_EXACT_BELOW,
    OUTPUT_FILES,
    AgentResults,
    _p_text,
    bootstrap_draws,
    compare,
    detect_kind,
    load_results,
    mcnemar,
    paired_interval,
)
from harness_adapters.builtin.evaluate import EvalConfig, run_evaluation
from harness_adapters.cli import main
from tagavlm_plugin.config_utils import ConfigError
from tests.adapters.builtin_world import write_world
from tests.reliability.fuzzing import expect_refusal

SPLIT = "val_tiny"
N_PATHS = 12
INSTRUCTIONS_PER_PATH = 3


# --------------------------------------------------------------------------- statistics
def _binomial_quantile(n: int, q: float) -> int:
    """Smallest k with P(Binomial(n, 1/2) <= k) >= q (closed form by summing the pmf)."""
    cdf = 0.0
    for k in range(n + 1):
        cdf += math.comb(n, k) / 2.0 ** n
        if cdf >= q:
            return k
    return n


def test_bootstrap_interval_equals_the_binomial_quantiles_of_path_resampling():
    # 20 paths of 3 instructions each; on 10 paths all three differences are 1, on the others 0. A resample
    # of 20 paths has mean K/20 with K ~ Binomial(20, 1/2), so the 95% percentile interval is that
    # binomial's 2.5% / 97.5% quantiles over 20. Resampling the 60 instructions instead would give
    # Binomial(60, 1/2)/60 quantiles (a narrower interval): the test tells the two apart.
    paths = 20
    groups = np.repeat(np.arange(paths), INSTRUCTIONS_PER_PATH)
    diffs = np.repeat((np.arange(paths) < paths // 2).astype(float), INSTRUCTIONS_PER_PATH)
    draws = bootstrap_draws(paths, 40_000, seed=3)
    mean, low, high = paired_interval(diffs, groups, draws)
    assert mean == 0.5
    assert low == pytest.approx(_binomial_quantile(paths, 0.025) / paths, abs=1e-12)
    assert high == pytest.approx(_binomial_quantile(paths, 0.975) / paths, abs=1e-12)
    per_instruction = _binomial_quantile(paths * INSTRUCTIONS_PER_PATH, 0.025) / (paths * INSTRUCTIONS_PER_PATH)
    assert low < per_instruction - 0.05


def test_identical_path_differences_give_a_zero_width_interval():
    groups = np.repeat(np.arange(7), [1, 2, 3, 3, 3, 2, 1])
    diffs = np.full(groups.size, 12.5)
    mean, low, high = paired_interval(diffs, groups, bootstrap_draws(7, 500, seed=0))
    assert (mean, low, high) == pytest.approx((12.5, 12.5, 12.5), abs=1e-12)


def test_bootstrap_is_seeded():
    a, b, c = (bootstrap_draws(9, 50, seed=s) for s in (1, 1, 2))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.all(a.sum(axis=1) == 9)


def test_mcnemar_exact_and_chi_square():
    small = mcnemar([1] * 1 + [0] * 6 + [1] * 5, [0] * 1 + [1] * 6 + [1] * 5)  # b = 1, c = 6
    assert (small.b, small.c, small.test) == (1, 6, "exact binomial")
    assert small.p_value == pytest.approx(2 * (1 + 7) / 2 ** 7)
    big = mcnemar([1] * 10 + [0] * 30, [0] * 10 + [1] * 30)  # b = 10, c = 30 >= MCNEMAR_EXACT_BELOW
    assert 10 + 30 >= MCNEMAR_EXACT_BELOW
    assert big.test == "chi-square (continuity corrected)"
    # chi2 = 19^2 / 40 with 1 d.o.f.: P(chi2 > x) = P(|Z| > sqrt(x)) for a standard normal Z.
    assert big.p_value == pytest.approx(2 * (1 - NormalDist().cdf(math.sqrt(19 ** 2 / 40))), rel=1e-9)
    assert mcnemar([1, 0], [1, 0]).p_value == 1.0
    huge = mcnemar([0] * 2000, [1] * 2000)  # the chi-square tail underflows: printed as a bound, not "0"
    assert huge.p_value == 0.0 and _p_text(huge.p_value) == "<1e-300" and _p_text(0.0123456) == "0.0123"


# --------------------------------------------------------------------------- inputs and the command
@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("compare")
    world = write_world(root / "data", n_paths=N_PATHS)
    out = {}
    for agent in ("shortest", "random", "stop"):
        out[agent] = root / agent
        run_evaluation(EvalConfig(agent=agent, split=SPLIT, data_dir=world, output=out[agent], progress=False),
                       stream=open("/dev/null", "w"))
    return world, root, out


def _records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "results.jsonl").read_text().splitlines() if line.strip()]


def _duet_file(run: Path, path: Path, detailed: bool) -> Path:
    preds = [{"instr_id": r["instr_id"], "trajectory": r["trajectory"]} for r in _records(run)]
    if detailed:
        for p in preds:
            p["details"] = {p["trajectory"][-1][-1]: {"stop_prob": 0.9}}
    path.write_text(json.dumps(preds))
    return path


def _mapgpt_folder(run: Path, folder: Path) -> Path:
    folder.mkdir()
    for r in _records(run):
        case = {"instr_id": r["instr_id"], "trajectory": r["trajectory"], "a_t": {"0": 1}, "scan": r["scan"],
                "gt_traj": [], "evaluation": {}}
        (folder / f"case_InstrID_{r['instr_id']}.json").write_text(json.dumps(case))
    return folder


def test_every_input_format_scores_like_the_run(runs, tmp_path):
    world, _, out = runs
    run = out["random"]
    files = {
        "duet": _duet_file(run, tmp_path / f"submit_{SPLIT}.json", detailed=False),
        "duet_detail": _duet_file(run, tmp_path / f"detail_{SPLIT}.json", detailed=True),
        "mapgpt": _mapgpt_folder(run, tmp_path / "preds"),
        "submission": run / f"submit_{SPLIT}.json",
    }
    kinds = {name: detect_kind(path) for name, path in files.items()}
    assert kinds == {"duet": "duet", "duet_detail": "duet", "mapgpt": "mapgpt", "submission": "submission"}
    assert detect_kind(run) == "run" and detect_kind(run / "results.jsonl") == "run"
    one_case = next(files["mapgpt"].iterdir())
    assert detect_kind(one_case) == "mapgpt"
    reference = load_results(run)
    assert (reference.name, reference.split, len(reference.episodes)) == ("random", SPLIT, N_PATHS * 3)
    for name, path in files.items():
        split = SPLIT if name in ("mapgpt", "submission") else None  # DUET's file names carry the split
        agent = load_results(path, split, world, name=name)
        assert set(agent.episodes) == set(reference.episodes), name
        for instr_id, metrics in reference.episodes.items():
            assert agent.episodes[instr_id] == pytest.approx(metrics, abs=1e-12), (name, instr_id)


def test_two_identical_runs_differ_by_zero_with_zero_width(runs, tmp_path, capsys):
    _, _, out = runs
    code = main(["compare", str(out["random"]), str(out["random"] / "results.jsonl"), str(out["shortest"]),
                 "--name", "random", "--name", "again", "--output", str(tmp_path / "cmp")])
    assert code == 0
    printed = capsys.readouterr().out
    assert f"### {SPLIT}: {N_PATHS * 3} episodes, reference random" in printed
    assert "+0.00 [+0.00, +0.00]" in printed
    payload = json.loads((tmp_path / "cmp" / OUTPUT_FILES["json"]).read_text())
    (split,) = payload["splits"]
    for metric in ("SR", "SPL"):
        assert split["paired"]["again"][metric] == {"diff": 0.0, "low": 0.0, "high": 0.0}
    assert split["mcnemar"]["again"]["p_value"] == 1.0
    assert split["table"]["shortest"]["SR"] == 100.0 and split["table"]["shortest"]["episodes"] == N_PATHS * 3
    assert set(split["table"]["random"]) == {"TL", "NE", "OSR", "SR", "SPL", "nDTW", "SDTW", "CLS", "episodes"}
    assert split["paired"]["shortest"]["SR"]["diff"] == pytest.approx(100.0 - split["table"]["random"]["SR"])
    for name in OUTPUT_FILES.values():
        assert (tmp_path / "cmp" / name).stat().st_size > 0


def _cut_run(run: Path, folder: Path, drop: int) -> Path:
    folder.mkdir()
    (folder / "run.json").write_text((run / "run.json").read_text())
    lines = (run / "results.jsonl").read_text().splitlines()
    (folder / "results.jsonl").write_text("\n".join(lines[:-drop]) + "\n")
    return folder


def test_missing_episodes_are_refused_with_the_count_unless_intersect(runs, tmp_path, capsys):
    _, _, out = runs
    cut = _cut_run(out["shortest"], tmp_path / "cut", drop=4)
    last = _records(out["shortest"])[-1]["instr_id"]
    expect_refusal(["compare", out["random"], cut], names=[str(cut), f"lacks 4 of the reference's {N_PATHS * 3}",
                                                         last, "--intersect"], protect=[cut])
    assert main(["compare", str(out["random"]), str(cut), "--intersect"]) == 0
    printed = capsys.readouterr().out
    assert f"{N_PATHS * 3 - 4} episodes" in printed and "left out: random 4" in printed


def test_bad_inputs_are_refused_naming_the_file(runs, tmp_path):
    world, _, out = runs
    duet = _duet_file(out["random"], tmp_path / f"submit_{SPLIT}.json", detailed=False)
    expect_refusal(["compare", out["random"], duet], names=[str(duet), "--data-dir"])
    preds = _mapgpt_folder(out["random"], tmp_path / "preds")
    expect_refusal(["compare", out["random"], preds, "--data-dir", world], names=[str(preds), "--split"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"instr_id": "nope_0", "trajectory": [["g00"]]}]))
    expect_refusal(["compare", bad, "--split", SPLIT, "--data-dir", world], names=[str(bad), "nope_0"])
    broken = tmp_path / "broken.json"
    broken.write_text("[{")
    expect_refusal(["compare", broken], names=[str(broken)])
    expect_refusal(["compare", out["random"], "--reference", "nobody"], names=["nobody"])
    expect_refusal(["compare", out["random"], out["random"]], names=["--name"])


def test_reference_defaults_to_the_first_and_splits_get_their_own_tables():
    def agent(name: str, split: str, success: list[float]) -> AgentResults:
        episodes = {f"{k // 3}_{k % 3}": {"success": s, "spl": s * 0.5, "trajectory_lengths": 1.0, "nav_error": 0.0,
                                          "oracle_error": 0.0, "action_steps": 1, "trajectory_steps": 1,
                                          "oracle_success": s, "nDTW": 0.5, "SDTW": 0.5 * s, "CLS": 0.5}
                    for k, s in enumerate(success)}
        return AgentResults(name, split, Path(name), "run", episodes)

    results = compare([agent("a", "s1", [1, 0, 0, 1, 1, 1]), agent("b", "s1", [1, 1, 1, 1, 1, 1]),
                       agent("b", "s2", [0, 0, 0])], resamples=200)
    assert [r.split for r in results] == ["s1", "s2"]
    assert results[0].reference == "a" and results[1].reference == "b"
    assert results[0].paired["b"]["SR"].diff == pytest.approx(100 * 2 / 6)
    assert results[0].paired["b"]["SPL"].diff == pytest.approx(50 * 2 / 6)
    with pytest.raises(ConfigError, match="--reference"):
        compare([agent("a", "s1", [1])], reference="z")


def test_the_report_table_puts_each_interval_after_its_column():
    from harness_adapters.analysis.report import markdown_table

    rows = {"random": {"TL": 1, "NE": 2, "OSR": 3, "SR": 4, "SPL": 5, "nDTW": 6},
            "model": {"TL": 1, "NE": 2, "OSR": 3, "SR": 9, "SPL": 8, "nDTW": 6}}
    table = markdown_table(rows, intervals={"model": {"SR": "+5.00 [+1.00, +9.00]", "SPL": "+3.00 [+0.00, +6.00]"}},
                           reference="random")
    header, _, random_row, model_row = ([c.strip() for c in line.split("|")[1:-1]] for line in table.splitlines())
    assert header == ["agent", "TL", "NE", "OSR", "SR", "ΔSR vs random [95% CI]", "SPL", "ΔSPL vs random [95% CI]",
                      "nDTW"]
    assert random_row[5] == "—" and model_row[5] == "+5.00 [+1.00, +9.00]" and model_row[7] == "+3.00 [+0.00, +6.00]"
    assert "Δ" not in markdown_table(rows)
