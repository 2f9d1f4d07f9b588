"""``tagavlm compare``: several agents' results side by side, with paired statistics.

Inputs may be any mix of

- our run folders or their ``results.jsonl`` (the episode metrics are read as stored; the split
  comes from the folder's ``run.json``);
- DUET's predictions (``submit_{split}.json`` / ``detail_{split}.json`` written by ``main_nav.py``,
  with or without ``--detailed_output``): a list of ``{instr_id, trajectory: [[start], [vps], ...]}``;
- MapGPT's saved predictions (``--save_pred``: a folder of ``case_InstrID_{instr_id}.json`` files,
  each ``{instr_id, trajectory, a_t, scan, gt_traj, evaluation}``, or one such file);
- R2R leaderboard submissions (a list of ``{instr_id, trajectory: [[vp, heading, elevation], ...]}``),
  validated like the leaderboard does.

The dataset (``--dataset r2r|r4r|reverie``, default R2R; a run folder's ``run.json`` ``dataset``)
decides the ground truth and the rules: every input, our runs included, is rescored with
``get_dataset(name).score`` (the code ``tagavlm eval`` scores with: DUET's formulas) after the
trajectory is checked as the official evaluations check it, so every row of a table comes from the
same code. One table per dataset and split, its columns the dataset's: TL, NE, OSR, SR, SPL, nDTW,
SDTW, CLS on R2R and R4R; TL, OSR, SR, SPL, RGS, RGSPL on REVERIE; then episodes. On REVERIE the
predicted object comes from our records' ``pred_obj_id``, DUET's ``pred_objid`` and the leaderboard's
``predObjId`` (-1 = none; the submission validated by ``get_dataset("reverie").validate_submission``).

Against a reference agent, on the same episodes, each agent gets the SR and SPL (and on REVERIE RGS)
differences with a paired bootstrap 95% interval that resamples *paths*: a path's three instructions
share a start, goal and house, so their outcomes are correlated and resampling instructions would
give intervals that are too narrow (REVERIE: every instruction of a ``path_id``, whatever its object).
McNemar's test on SR (on REVERIE also on RGS) is added (exact binomial when fewer than
:data:`MCNEMAR_EXACT_BELOW` episodes are discordant, else chi-square with continuity correction);
it treats episodes as independent, so the bootstrap interval is the figure to trust. Agents whose
episode sets differ from the reference's are refused (the message counts and names the missing
episodes) unless ``intersect`` is set, which restricts the split's table to the shared episodes.
"""
from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harness_adapters.analysis.ground_truth import GroundTruth, run_dataset, submission_triples
from harness_adapters.builtin.evaluate import RESULTS_FILE, RUN_FILE
from harness_adapters.builtin.metrics import EPISODE_METRIC_KEYS, PERCENT, aggregate
from harness_adapters.builtin.submission import SubmissionError
from harness_adapters.datasets import DEFAULT_DATASET, Dataset, get_dataset
from tagavlm_plugin.config_utils import ConfigError
from tagavlm_plugin.errors import parse_json_line, read_json_file, read_text_file

MAPGPT_CASE_PREFIX = "case_InstrID_"
"""MapGPT's ``BaseAgent.test`` saves one ``case_InstrID_{instr_id}.json`` per episode with ``--save_pred``."""
DUET_FILE_SPLIT = re.compile(r"^(?:submit|detail)_(?P<split>.+)\.json$")
"""DUET's ``main_nav.py`` names its prediction files ``{submit|detail}_{env_name}.json``."""
TRIPLE_LEN = 3
DUET_OBJECT_KEY = "pred_objid"
"""The predicted object of an entry of DUET's REVERIE predictions (``reverie/agent_obj.py``'s results)."""
SUBMISSION_OBJECT_KEY = "predObjId"
"""The predicted object of a REVERIE leaderboard entry (-1: none)."""

TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("TL", "lengths"), ("NE", "nav_error"), ("OSR", "oracle_sr"), ("SR", "sr"), ("SPL", "spl"),
    ("nDTW", "nDTW"), ("SDTW", "SDTW"), ("CLS", "CLS"),
)
"""(column, DUET aggregate key) of the R2R comparison table; ``episodes`` follows (other datasets:
:func:`table_columns`)."""
PAIRED_METRICS: tuple[tuple[str, str], ...] = (("SR", "success"), ("SPL", "spl"))
"""(column, per-episode key) of the metrics compared pairwise (grounding datasets add RGS)."""
GROUNDING_PAIRED: tuple[str, str] = ("RGS", "rgs")
GROUNDING_EPISODE_KEYS = ("action_steps", "trajectory_steps", "trajectory_lengths", "success", "oracle_success",
                          "spl", "rgs", "rgspl")
"""Per-episode keys of a grounding dataset's scores (REVERIE's ``_eval_item``, ``datasets.reverie``)."""
STEPS_COLUMN = "steps"
DEFAULT_RESAMPLES = 10_000
DEFAULT_SEED = 0
CONFIDENCE = 0.95
MCNEMAR_EXACT_BELOW = 25
"""Fewer discordant episodes than this: McNemar's exact binomial test (the chi-square approximation
is poor for small counts); otherwise chi-square with continuity correction."""
RESAMPLE_CHUNK = 2_000
"""Bootstrap resamples drawn per block (bounds memory at ``chunk x paths`` floats)."""
MAX_RESAMPLES = 1_000_000
"""Most bootstrap resamples ``--resamples`` takes (time grows linearly: ~2 min per million on val_unseen)."""
MARKDOWN_MIN_WIDTH = 4
"""Narrowest Markdown table column: its separator cell is then at least ``---:`` (GitHub-style
Markdown rejects a table whose separator cell is a bare ``:``)."""
MISSING_SHOWN = 5
"""Missing episode ids named in a refusal (then "...")."""
P_VALUE_FLOOR = 1e-300
"""Below this a p-value is printed as ``<1e-300`` (the chi-square tail underflows to 0 near 1e-308)."""
OUTPUT_FILES = {"json": "compare.json", "markdown": "compare.md", "png": "compare.png"}
RESCORE_REL_TOL = 1e-9
RESCORE_ABS_TOL = 1e-9
"""A run's stored metric and the one rescored from its trajectory must agree to this (the same code
computes both, so they agree exactly unless the record was edited or the data differ)."""


def _dataset(dataset: str | Dataset | None) -> Dataset:
    return dataset if isinstance(dataset, Dataset) else get_dataset(dataset, "--dataset")


def table_columns(dataset: str | Dataset | None = None) -> tuple[tuple[str, str], ...]:
    """(column, aggregate key) of a dataset's table: its summary columns without ``steps``."""
    return tuple(c for c in _dataset(dataset).summary_columns if c[0] != STEPS_COLUMN)


def paired_metrics(dataset: str | Dataset | None = None) -> tuple[tuple[str, str], ...]:
    """(column, per-episode key) compared pairwise: SR and SPL, plus RGS on a grounding dataset."""
    return PAIRED_METRICS + ((GROUNDING_PAIRED,) if _dataset(dataset).grounding else ())


def episode_keys(dataset: str | Dataset | None = None) -> tuple[str, ...]:
    """The per-episode score keys a dataset's records carry (and a rescore must reproduce)."""
    return GROUNDING_EPISODE_KEYS if _dataset(dataset).grounding else EPISODE_METRIC_KEYS


@dataclass
class AgentResults:
    """One input: an agent's per-episode metrics (DUET's per-episode keys, rates 0/1) on one split."""

    name: str
    split: str
    source: Path
    kind: str
    """``run``, ``duet``, ``mapgpt`` or ``submission``."""
    episodes: dict[str, dict[str, float]]
    """``instr_id`` -> the dataset's per-episode scores (``Dataset.score(...)["metrics"]``)."""
    dataset: str = DEFAULT_DATASET


@dataclass(frozen=True)
class Interval:
    """A difference (agent - reference, x100) and its bootstrap interval."""

    diff: float
    low: float
    high: float

    def to_dict(self) -> dict[str, float]:
        return {"diff": self.diff, "low": self.low, "high": self.high}

    def text(self) -> str:
        return f"{self.diff:+.2f} [{self.low:+.2f}, {self.high:+.2f}]"


@dataclass(frozen=True)
class McNemar:
    """McNemar's test on paired successes: ``b`` = only the reference succeeded, ``c`` = only the agent."""

    b: int
    c: int
    p_value: float
    test: str
    """``exact binomial`` or ``chi-square (continuity corrected)``."""

    def to_dict(self) -> dict[str, Any]:
        return {"b": self.b, "c": self.c, "p_value": self.p_value, "test": self.test}


@dataclass
class SplitComparison:
    """The table and paired statistics of one split."""

    split: str
    reference: str
    episodes: int
    rows: dict[str, dict[str, float]]
    """agent -> column -> value (``episodes`` included)."""
    paired: dict[str, dict[str, Interval]] = field(default_factory=dict)
    """agent (not the reference) -> ``SR`` / ``SPL`` -> :class:`Interval`."""
    mcnemar: dict[str, McNemar] = field(default_factory=dict)
    """agent (not the reference) -> McNemar's test on SR."""
    mcnemar_rgs: dict[str, McNemar] = field(default_factory=dict)
    """On a grounding dataset: agent -> McNemar's test on RGS (naming the target is 0/1 too)."""
    dropped: dict[str, int] = field(default_factory=dict)
    """With ``intersect``: agent -> episodes left out because another agent lacks them."""
    dataset: str = DEFAULT_DATASET

    @property
    def title(self) -> str:
        """``val_unseen`` on R2R (as before datasets existed), ``reverie val_unseen`` otherwise."""
        return self.split if self.dataset == DEFAULT_DATASET else f"{self.dataset} {self.split}"

    def to_dict(self) -> dict[str, Any]:
        out = {
            "split": self.split, "reference": self.reference, "episodes": self.episodes, "table": self.rows,
            "paired": {a: {m: iv.to_dict() for m, iv in ivs.items()} for a, ivs in self.paired.items()},
            "mcnemar": {a: t.to_dict() for a, t in self.mcnemar.items()},
            "dropped": self.dropped,
        }
        if self.mcnemar_rgs:
            out["mcnemar_rgs"] = {a: t.to_dict() for a, t in self.mcnemar_rgs.items()}
        if self.dataset != DEFAULT_DATASET:  # R2R's compare.json stays as it was
            out = {"dataset": self.dataset, **out}
        return out


# --------------------------------------------------------------------------- statistics
def path_of(instr_id: str, dataset: str | Dataset | None = None) -> str:
    """The unit the bootstrap resamples: R2R's (and R4R's) ``{path_id}_{k}`` -> ``path_id``; on a
    grounding dataset (REVERIE's ``{path_id}_{objId}_{j}``) the ``path_id``, so the instructions of
    every object of one path go together."""
    if dataset is not None and _dataset(dataset).grounding:
        return instr_id.split("_", 1)[0]
    return instr_id.rsplit("_", 1)[0]


@dataclass(frozen=True)
class Resamples:
    """The seeded path resamples of one split, drawn block by block (:data:`RESAMPLE_CHUNK` rows at a
    time), so memory stays at ``chunk x paths`` whatever ``resamples`` is. Every call of
    :meth:`blocks` draws the same rows, so every agent and metric sees the same resamples, equal to
    :func:`bootstrap_draws`'s matrix."""

    n_groups: int
    resamples: int
    seed: int

    def __post_init__(self) -> None:
        if self.n_groups < 1:
            raise ValueError("the bootstrap needs at least one path")
        check_resamples(self.resamples)

    def blocks(self):
        rng = np.random.default_rng(self.seed)
        p = np.full(self.n_groups, 1.0 / self.n_groups)
        for start in range(0, self.resamples, RESAMPLE_CHUNK):
            size = min(RESAMPLE_CHUNK, self.resamples - start)
            yield rng.multinomial(self.n_groups, p, size=size).astype(np.float64)


def check_resamples(resamples: int) -> int:
    """``resamples`` when within ``1..MAX_RESAMPLES``, else ValueError saying why."""
    if resamples < 1:
        raise ValueError(f"resamples: must be >= 1, got {resamples}")
    if resamples > MAX_RESAMPLES:
        raise ValueError(f"resamples: at most {MAX_RESAMPLES:,}, got {resamples:,} (each resample draws every "
                         "path, about 2 minutes per million on val_unseen; beyond 10^5 the interval's Monte-Carlo "
                         "error is already below 0.05 points)")
    return resamples


def bootstrap_draws(n_groups: int, resamples: int, seed: int) -> np.ndarray:
    """``(resamples, n_groups)`` counts: how often each group is drawn in each resample of ``n_groups``
    groups with replacement (the rows of :class:`Resamples`, as one matrix)."""
    return np.concatenate(list(Resamples(n_groups, resamples, seed).blocks()))


def paired_interval(diffs: np.ndarray, groups: np.ndarray, draws: "np.ndarray | Resamples",
                    confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """Mean of ``diffs`` and its percentile bootstrap interval, resampling whole groups.

    ``groups[i]`` in ``0..G-1`` is episode ``i``'s path; ``draws`` is :class:`Resamples` (or the
    matrix of :func:`bootstrap_draws`) with ``G`` groups. A resample's statistic is the mean over
    the episodes of the drawn paths (a path drawn twice counts twice), i.e.
    ``sum(count * path_sum) / sum(count * path_size)``.
    """
    diffs = np.asarray(diffs, dtype=np.float64)
    if isinstance(draws, Resamples):
        n_groups, blocks = draws.n_groups, draws.blocks()
    else:
        n_groups = draws.shape[1]
        blocks = (draws[i:i + RESAMPLE_CHUNK] for i in range(0, draws.shape[0], RESAMPLE_CHUNK))
    sums = np.bincount(groups, weights=diffs, minlength=n_groups)
    sizes = np.bincount(groups, minlength=n_groups).astype(np.float64)
    stats = np.concatenate([(block @ sums) / (block @ sizes) for block in blocks])
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(stats, [tail, 1.0 - tail])
    return float(diffs.mean()), float(low), float(high)


def mcnemar(reference_success: Sequence[float], agent_success: Sequence[float]) -> McNemar:
    """McNemar's two-sided test on paired 0/1 outcomes (see :data:`MCNEMAR_EXACT_BELOW`)."""
    ref = np.asarray(reference_success, dtype=bool)
    agent = np.asarray(agent_success, dtype=bool)
    b = int(np.sum(ref & ~agent))
    c = int(np.sum(agent & ~ref))
    n = b + c
    if n < MCNEMAR_EXACT_BELOW:
        # Under H0 each discordant pair goes either way with probability 1/2: b ~ Binomial(n, 1/2).
        tail = sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2.0 ** n
        return McNemar(b, c, min(1.0, 2.0 * tail), "exact binomial")
    chi2 = (abs(b - c) - 1.0) ** 2 / n
    # Survival function of chi-square with 1 degree of freedom.
    return McNemar(b, c, math.erfc(math.sqrt(chi2 / 2.0)), "chi-square (continuity corrected)")


# --------------------------------------------------------------------------- reading inputs
def _read_json(path: Path) -> Any:
    return read_json_file(path, "predictions or run record", ConfigError)


@dataclass
class _RunRecords:
    """What :func:`_read_run` found in one of our run folders (or a bare ``results.jsonl``)."""

    agent: str | None
    split: str | None
    data_dir: Path | None
    """The run's ``run.json`` ``data_dir`` (where its trajectories can be rescored)."""
    results: Path
    trajectories: dict[str, list[list[str]]]
    """``instr_id`` -> DUET's nested trajectory, for records that carry one (rescored)."""
    stored: dict[str, dict[str, float]]
    """``instr_id`` -> the record's stored ``metrics``."""
    lines: dict[str, int]
    dataset: Dataset = field(default_factory=lambda: get_dataset(None))
    objects: dict[str, str | None] = field(default_factory=dict)
    """``instr_id`` -> the record's ``pred_obj_id`` (grounding datasets)."""


def _check_metrics(where: str, metrics: object, keys: Sequence[str] = EPISODE_METRIC_KEYS) -> dict[str, float]:
    """A record's stored per-episode metrics: every key the table needs, each a finite number."""
    if not isinstance(metrics, dict):
        raise ConfigError(f"{where}: 'metrics' must be an object, got {type(metrics).__name__}")
    for key in keys:
        if key not in metrics:
            raise ConfigError(f"{where}: 'metrics' has no {key!r}")
        value = metrics[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{where}: metric {key!r} must be a finite number, got {value!r}")
    return metrics


def _is_nested_trajectory(trajectory: object) -> bool:
    return isinstance(trajectory, list) and bool(trajectory) and all(
        isinstance(step, list) and all(isinstance(v, str) for v in step) for step in trajectory)


def _object_id(value: object, where: str, key: str, none: object = None) -> str | None:
    """A predicted object id as the dataset scores it (a digit string, or None for no prediction):
    ours (``pred_obj_id``: a string or null), DUET's (``pred_objid``: int, digit string or null),
    the leaderboard's (``predObjId``: int, ``none`` = -1 for no object)."""
    if value is None or (none is not None and not isinstance(value, bool) and value == none):
        return None
    if isinstance(value, bool) or not isinstance(value, (int, str)) or not str(value).isdigit():
        raise ConfigError(f"{where}: {key!r} must be an object id (digits) or null, got {value!r:.40}")
    return str(value)


def _read_run(path: Path, dataset: str | None = None) -> _RunRecords:
    """Our run folder or ``results.jsonl``: every record checked (a string ``instr_id`` given once,
    a DUET-style trajectory or finite stored metrics); never repaired (read-only, unlike
    ``evaluate.read_results``, which trims the torn last line of a run still writing). The dataset is
    the ``run.json``'s (absent: R2R); ``dataset`` (``--dataset``) naming another is refused."""
    from harness_adapters.analysis.ground_truth import read_run_record

    results = path / RESULTS_FILE if path.is_dir() else path
    run = read_run_record(results)
    agent, split, data_dir = run.get("agent"), run.get("split"), run.get("data_dir")
    if not results.is_file():
        raise ConfigError(f"{path}: no {RESULTS_FILE} (not a run folder of tagavlm eval)")
    ds = run_dataset(run, dataset, path)
    keys = episode_keys(ds)
    records = _RunRecords(agent, split, Path(data_dir) if data_dir else None, results, {}, {}, {}, ds)
    for n, line in enumerate(read_text_file(results, "run results", ConfigError).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = parse_json_line(line)
        except ValueError:
            raise ConfigError(f"{results}: line {n} is not valid JSON") from None
        if not isinstance(record, dict) or "instr_id" not in record:
            raise ConfigError(f"{results}: line {n} is not a result record (no instr_id)")
        instr_id = record["instr_id"]
        if not isinstance(instr_id, str):
            raise ConfigError(f"{results}: line {n}: instr_id must be a string like '4332_0', got {instr_id!r}")
        where = f"{results}: line {n} (instr_id {instr_id})"
        if instr_id in records.lines:
            raise ConfigError(f"{where}: instr_id repeats line {records.lines[instr_id]} (a run records each "
                              "episode once)")
        records.lines[instr_id] = n
        if "metrics" not in record:
            raise ConfigError(f"{results}: episode {instr_id} has no metrics "
                              "(a split without ground truth cannot be compared)")
        records.stored[instr_id] = _check_metrics(where, record["metrics"], keys)
        if ds.grounding:
            if "pred_obj_id" not in record:
                raise ConfigError(f"{where}: no 'pred_obj_id' (a {ds.name} record names its predicted object, "
                                  "null for none)")
            pred = record["pred_obj_id"]
            if pred is not None and not isinstance(pred, str):
                raise ConfigError(f"{where}: 'pred_obj_id' must be an object id string or null, got {pred!r:.40}")
            records.objects[instr_id] = _object_id(pred, where, "pred_obj_id")
        if "trajectory" in record:
            if not _is_nested_trajectory(record["trajectory"]):
                raise ConfigError(f"{where}: trajectory must be [[start], [viewpoints...], ...]")
            records.trajectories[instr_id] = record["trajectory"]
    if not records.lines:
        raise ConfigError(f"{results}: no episodes")
    return records


def _run_episodes(path: Path, records: _RunRecords, split: str, scorer: "Scorer") -> dict[str, dict[str, float]]:
    """A run's per-episode metrics, rescored from the trajectories (the default wherever a record has
    one): a stored value that differs from its trajectory's is refused naming the line, so an edited
    or forged ``results.jsonl`` cannot enter a comparison."""
    if not records.trajectories:
        return records.stored
    if scorer.data_dir is None:
        if records.data_dir is None or not records.data_dir.is_dir():
            where = f"its run.json names {records.data_dir}, not found" if records.data_dir else "no run.json names it"
            raise ConfigError(f"{path}: --data-dir is needed to rescore its trajectories against the {split} "
                              f"ground truth ({where})")
        scorer = Scorer(records.data_dir)
    rescored = scorer.score(split, records.results, records.trajectories, records.objects or None,
                            dataset=records.dataset)
    episodes = dict(records.stored)
    for instr_id, metrics in rescored.items():
        stored = records.stored[instr_id]
        for key in episode_keys(records.dataset):
            if not math.isclose(stored[key], metrics[key], rel_tol=RESCORE_REL_TOL, abs_tol=RESCORE_ABS_TOL):
                raise ConfigError(f"{records.results}: line {records.lines[instr_id]} (instr_id {instr_id}): stored "
                                  f"{key} {stored[key]!r} differs from its trajectory's {metrics[key]!r} (an edited "
                                  "record, or a run scored on other data: pass the run's --data-dir)")
        episodes[instr_id] = metrics
    return episodes


def detect_kind(path: Path) -> str:
    """Which format ``path`` holds: ``run``, ``duet``, ``mapgpt`` or ``submission``."""
    if not path.exists():
        raise ConfigError(f"{path}: not found")
    if path.is_dir():
        if (path / RESULTS_FILE).is_file():
            return "run"
        if any(path.glob(f"{MAPGPT_CASE_PREFIX}*.json")):
            return "mapgpt"
        raise ConfigError(f"{path}: a folder with neither {RESULTS_FILE} (tagavlm eval) nor "
                          f"{MAPGPT_CASE_PREFIX}*.json files (MapGPT --save_pred)")
    if path.suffix == ".jsonl":
        return "run"
    data = _read_json(path)
    if isinstance(data, dict):
        if "instr_id" in data and "trajectory" in data:
            return "mapgpt"
        raise ConfigError(f"{path}: a JSON object that is not a MapGPT case file (no instr_id/trajectory)")
    if not isinstance(data, list) or not data:
        raise ConfigError(f"{path}: expected a non-empty JSON list of predictions")
    first = data[0]
    if not isinstance(first, dict) or "trajectory" not in first or not isinstance(first["trajectory"], list):
        raise ConfigError(f"{path}: entry 0 has no 'trajectory' list")
    steps = first["trajectory"]
    if steps and isinstance(steps[0], list) and len(steps[0]) == TRIPLE_LEN \
            and all(isinstance(x, (int, float)) for x in steps[0][1:]):
        return "submission"
    return "duet"


def _split_from_name(path: Path) -> str | None:
    match = DUET_FILE_SPLIT.match(path.name)
    return match.group("split") if match else None


class Scorer:
    """Scores trajectories of a dataset's splits against their ground truth (each split loaded once,
    with the dataset's own loader: :class:`~harness_adapters.analysis.ground_truth.GroundTruth`)."""

    def __init__(self, data_dir: Path | None, dataset: str | Dataset | None = None) -> None:
        self.data_dir = data_dir
        self.dataset = _dataset(dataset)
        """The dataset of inputs that do not record one (``--dataset``; default R2R)."""
        self.explicit = dataset is not None
        """Whether ``dataset`` was named (a run folder on another dataset is then refused)."""
        self._truths: dict[str, GroundTruth] = {}

    def truth(self, source: Path, split: str, dataset: Dataset | None = None) -> GroundTruth:
        dataset = dataset or self.dataset
        if self.data_dir is None:
            raise ConfigError(f"{source}: --data-dir is needed to score it against the {dataset.name} {split} "
                              "ground truth")
        if dataset.name not in self._truths:
            self._truths[dataset.name] = GroundTruth(self.data_dir, dataset)
        return self._truths[dataset.name]

    def score(self, split: str, source: Path, trajectories: Mapping[str, list[list[str]]],
              objects: Mapping[str, str | None] | None = None, dataset: Dataset | None = None
              ) -> dict[str, dict]:
        """``instr_id`` -> the dataset's per-episode metrics for DUET-style nested trajectories (and,
        on a grounding dataset, the predicted object of each in ``objects``); unknown ids are named."""
        truth = self.truth(source, split, dataset)
        grounding = truth.dataset.grounding
        if grounding and objects is None:
            raise ConfigError(f"{source}: {truth.dataset.name} predictions must name the predicted object of "
                              "every episode")
        out = {}
        for instr_id, trajectory in trajectories.items():
            item = truth.item(split, instr_id, source)
            record: dict[str, Any] = {"instr_id": instr_id, "trajectory": trajectory,
                                      "submission": submission_triples(trajectory)}
            if grounding:
                record["pred_obj_id"] = objects[instr_id]
            out[instr_id] = truth.score(item, record, source)["metrics"]
        return out

    def validate_submission(self, split: str, source: Path, entries: list, dataset: Dataset | None = None) -> None:
        """The dataset's leaderboard validator (``require_all=False``: a subset of the split is compared)."""
        truth = self.truth(source, split, dataset)
        try:
            truth.dataset.validate_submission(entries, truth.episodes(split), truth.connectivity, require_all=False)
        except SubmissionError as exc:
            raise ConfigError(f"{source}: {exc}") from None


def _nested_from_triples(triples: list) -> list[list[str]]:
    """A leaderboard trajectory as DUET's nested path: one hop per change of viewpoint."""
    viewpoints = [t[0] for t in triples]
    nested = [[viewpoints[0]]]
    for prev, vp in zip(viewpoints[:-1], viewpoints[1:]):
        if vp != prev:
            nested.append([vp])
    return nested


def _entries(path: Path, kind: str) -> list:
    if kind == "mapgpt" and path.is_dir():
        return [_read_json(p) for p in sorted(path.glob(f"{MAPGPT_CASE_PREFIX}*.json"))]
    data = _read_json(path)
    return [data] if isinstance(data, dict) else data


def _trajectories(path: Path, entries: list, grounding: bool = False
                  ) -> tuple[dict[str, list[list[str]]], dict[str, str | None] | None]:
    """DUET / MapGPT entries as ``instr_id`` -> nested trajectory and, on a grounding dataset,
    ``instr_id`` -> DUET's ``pred_objid`` (every entry must carry it: null for no object)."""
    out: dict[str, list[list[str]]] = {}
    objects: dict[str, str | None] = {}
    for n, entry in enumerate(entries):
        if not isinstance(entry, dict) or "instr_id" not in entry or "trajectory" not in entry:
            raise ConfigError(f"{path}: entry {n} has no instr_id/trajectory")
        instr_id = entry["instr_id"]
        if not isinstance(instr_id, str):
            raise ConfigError(f"{path}: entry {n}: instr_id must be a string like '4332_0', got {instr_id!r}")
        if not _is_nested_trajectory(entry["trajectory"]):
            raise ConfigError(f"{path}: entry {n} (instr_id {instr_id}): trajectory must be "
                              "[[start], [viewpoints...], ...]")
        if instr_id in out:
            raise ConfigError(f"{path}: entry {n}: instr_id {instr_id} appears twice")
        out[instr_id] = entry["trajectory"]
        if grounding:
            where = f"{path}: entry {n} (instr_id {instr_id})"
            if DUET_OBJECT_KEY not in entry:
                raise ConfigError(f"{where}: no {DUET_OBJECT_KEY!r} (DUET's REVERIE predictions name the "
                                  "predicted object, null for none)")
            objects[instr_id] = _object_id(entry[DUET_OBJECT_KEY], where, DUET_OBJECT_KEY)
    return out, (objects if grounding else None)


def _submission_objects(path: Path, entries: list) -> dict[str, str | None]:
    """``instr_id`` -> the leaderboard's ``predObjId`` (validated already; -1 = no object)."""
    from harness_adapters.datasets.reverie import NO_OBJECT

    return {e["instr_id"]: _object_id(e[SUBMISSION_OBJECT_KEY], f"{path}: instr_id {e['instr_id']}",
                                      SUBMISSION_OBJECT_KEY, none=NO_OBJECT) for e in entries}


def load_results(path: str | Path, split: str | None = None, data_dir: str | Path | None = None,
                 name: str | None = None, scorer: Scorer | None = None,
                 dataset: str | Dataset | None = None) -> AgentResults:
    """Read one input (any format of the module docstring) into :class:`AgentResults`.

    ``split`` names the split of inputs that do not record it (DUET's files are named after it);
    a run folder of another split is refused. ``data_dir`` is needed for every input but our runs.
    ``dataset`` (``--dataset``) is the dataset of inputs that do not record one (default: the
    scorer's, R2R); a run folder whose ``run.json`` names another is refused.
    """
    path = Path(path)
    kind = detect_kind(path)
    explicit = _dataset(dataset) if dataset is not None else (scorer.dataset if scorer and scorer.explicit else None)
    scorer = scorer or Scorer(Path(data_dir) if data_dir is not None else None, explicit)
    if kind == "run":
        records = _read_run(path, explicit.name if explicit else None)
        run_split = records.split
        if split is not None and run_split is not None and run_split != split:
            raise ConfigError(f"{path}: a run on {run_split}, not on --split {split}")
        run_split = run_split or split
        if run_split is None:
            raise ConfigError(f"{path}: no {RUN_FILE} next to it says the split; pass --split")
        episodes = _run_episodes(path, records, run_split, scorer)
        return AgentResults(name or records.agent or path.stem, run_split, path, kind, episodes,
                            records.dataset.name)
    ds = explicit or scorer.dataset
    file_split = _split_from_name(path) if kind == "duet" or kind == "submission" else None
    split = split or file_split
    if split is None:
        raise ConfigError(f"{path}: the split is not in the file name; pass --split")
    entries = _entries(path, kind)
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{path}: expected a non-empty JSON list of predictions")
    if kind == "submission":
        scorer.validate_submission(split, path, entries, ds)
        trajectories = {e["instr_id"]: _nested_from_triples(e["trajectory"]) for e in entries}
        objects = _submission_objects(path, entries) if ds.grounding else None
    else:
        trajectories, objects = _trajectories(path, entries, ds.grounding)
    episodes = scorer.score(split, path, trajectories, objects, dataset=ds)
    return AgentResults(name or (path.name if path.is_dir() else path.stem), split, path, kind, episodes, ds.name)


# --------------------------------------------------------------------------- comparison
def dataset_means(episodes: Sequence[Mapping[str, float]], dataset: str | Dataset | None = None) -> dict[str, float]:
    """The dataset's averages of per-episode scores (``Dataset.aggregate``; rates x100). R2R's also
    averages the official evaluation's scores, which the table does not show: its DUET part is
    :func:`builtin.metrics.aggregate`."""
    ds = _dataset(dataset)
    if "official" in ds.gt_record_keys:
        return aggregate(list(episodes))
    return ds.aggregate([{"metrics": m} for m in episodes])


def table_row(episodes: Sequence[Mapping[str, float]], dataset: str | Dataset | None = None) -> dict[str, float]:
    """The comparison table's row (the dataset's aggregates, rates x100) and the episode count."""
    means = dataset_means(episodes, dataset)
    row = {column: means[key] for column, key in table_columns(dataset)}
    row["episodes"] = len(episodes)
    return row


def _missing_text(missing: Sequence[str]) -> str:
    shown = ", ".join(sorted(missing)[:MISSING_SHOWN])
    return shown + (", ..." if len(missing) > MISSING_SHOWN else "")


def compare_split(agents: Sequence[AgentResults], reference: str, intersect: bool = False,
                  resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED) -> SplitComparison:
    """Table and paired statistics of agents on one split (``reference`` among them)."""
    by_name = {a.name: a for a in agents}
    if reference not in by_name:
        raise ConfigError(f"--reference {reference!r} is not among the agents ({', '.join(by_name)})")
    split, dataset = agents[0].split, agents[0].dataset
    ref = by_name[reference]
    ref_ids = set(ref.episodes)
    shared = set(ref_ids)
    for agent in agents:
        ids = set(agent.episodes)
        if ids == ref_ids:
            continue
        if not intersect:
            missing, extra = ref_ids - ids, ids - ref_ids
            parts = []
            if missing:
                parts.append(f"lacks {len(missing)} of the reference's {len(ref_ids)} episodes "
                             f"({_missing_text(missing)})")
            if extra:
                parts.append(f"has {len(extra)} episodes the reference lacks ({_missing_text(extra)})")
            on = split if dataset == DEFAULT_DATASET else f"{dataset} {split}"
            raise ConfigError(f"{agent.source}: agent {agent.name!r} on {on} {' and '.join(parts)}; "
                              "paired statistics need the same episodes (pass --intersect to use the shared ones)")
        shared &= ids
    if not shared:
        raise ConfigError(f"{split}: the agents share no episodes")
    ids = sorted(shared)
    dropped = {a.name: len(a.episodes) - len(ids) for a in agents if len(a.episodes) != len(ids)}
    result = SplitComparison(split, reference, len(ids),
                             {a.name: table_row([a.episodes[i] for i in ids], dataset) for a in agents},
                             dropped=dropped, dataset=dataset)
    path_index: dict[str, int] = {}
    groups = np.array([path_index.setdefault(path_of(i, dataset), len(path_index)) for i in ids])
    draws = Resamples(len(path_index), resamples, seed)
    paired = paired_metrics(dataset)
    ref_values = {key: np.array([ref.episodes[i][key] for i in ids], dtype=np.float64) for _, key in paired}
    for agent in agents:
        if agent.name == reference:
            continue
        intervals = {}
        for column, key in paired:
            values = np.array([agent.episodes[i][key] for i in ids], dtype=np.float64)
            diff, low, high = paired_interval((values - ref_values[key]) * PERCENT, groups, draws)
            intervals[column] = Interval(diff, low, high)
        result.paired[agent.name] = intervals
        result.mcnemar[agent.name] = mcnemar(ref_values["success"], [agent.episodes[i]["success"] for i in ids])
        if GROUNDING_PAIRED in paired:
            key = GROUNDING_PAIRED[1]
            result.mcnemar_rgs[agent.name] = mcnemar(ref_values[key], [agent.episodes[i][key] for i in ids])
    return result


def compare(agents: Sequence[AgentResults], reference: str | None = None, intersect: bool = False,
            resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED) -> list[SplitComparison]:
    """One :class:`SplitComparison` per dataset and split, in the order they first appear.

    ``reference`` defaults to the first agent; on a split where it has no results, that split's
    first agent is the reference.
    """
    if not agents:
        raise ConfigError("nothing to compare: give at least one run or file")
    names = [a.name for a in agents]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    for name in duplicates:
        splits = [(a.dataset, a.split) for a in agents if a.name == name]
        if len(set(splits)) < len(splits):
            raise ConfigError(f"two inputs are named {name!r} on the same split; name them with --name")
    if reference is not None and reference not in names:
        raise ConfigError(f"--reference {reference!r} is not among the agents ({', '.join(dict.fromkeys(names))})")
    reference = reference or names[0]
    splits: dict[tuple[str, str], list[AgentResults]] = {}
    for agent in agents:
        splits.setdefault((agent.dataset, agent.split), []).append(agent)
    out = []
    for members in splits.values():
        ref = reference if any(a.name == reference for a in members) else members[0].name
        out.append(compare_split(members, ref, intersect, resamples, seed))
    return out


# --------------------------------------------------------------------------- output
def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(MARKDOWN_MIN_WIDTH, len(header[i]), *(len(r[i]) for r in rows)) for i in range(len(header))]

    def fmt(items: Sequence[str]) -> str:
        cells = [items[0].ljust(widths[0])] + [s.rjust(w) for s, w in zip(items[1:], widths[1:])]
        return "| " + " | ".join(cells) + " |"

    rule = "| " + " | ".join(["-" * widths[0]] + ["-" * (w - 1) + ":" for w in widths[1:]]) + " |"
    return "\n".join([fmt(header), rule, *(fmt(r) for r in rows)])


def _p_text(p_value: float) -> str:
    """A p-value to 3 significant digits; one that underflows double precision is shown as a bound."""
    return f"<{P_VALUE_FLOOR:.0e}" if p_value < P_VALUE_FLOOR else f"{p_value:.3g}"


def split_markdown(result: SplitComparison) -> str:
    """The split's metrics table and its paired-statistics table, as Markdown."""
    columns = [c for c, _ in table_columns(result.dataset)]
    metrics = _markdown(["agent", *columns, "episodes"],
                        [[a, *(f"{row[c]:.2f}" for c in columns), str(int(row["episodes"]))]
                         for a, row in result.rows.items()])
    lines = [f"### {result.title}: {result.episodes} episodes, reference {result.reference}", "", metrics]
    if result.dropped:
        lines += ["", "With --intersect, left out: " + ", ".join(f"{a} {n}" for a, n in result.dropped.items())]
    if result.paired:
        paired = [c for c, _ in paired_metrics(result.dataset)]
        stats = [[a, *(iv[c].text() for c in paired), f"{result.mcnemar[a].b}/{result.mcnemar[a].c}",
                  _p_text(result.mcnemar[a].p_value), result.mcnemar[a].test]
                 + ([f"{result.mcnemar_rgs[a].b}/{result.mcnemar_rgs[a].c}", _p_text(result.mcnemar_rgs[a].p_value)]
                    if result.mcnemar_rgs else [])
                 for a, iv in result.paired.items()]
        rgs_header = ["RGS b/c", "p (RGS)"] if result.mcnemar_rgs else []
        also = "; and on RGS (b = only the reference named the target)" if result.mcnemar_rgs else ""
        lines += ["", f"Difference from {result.reference} (x100, paired bootstrap {CONFIDENCE:.0%} interval over "
                  f"paths); McNemar on SR (b = only the reference succeeded, c = only the agent){also}:", "",
                  _markdown(["agent", *(f"Δ{c} [95% CI]" for c in paired), "McNemar b/c", "p", "test", *rgs_header],
                            stats)]
    return "\n".join(lines)


def to_markdown(results: Sequence[SplitComparison]) -> str:
    return "\n\n".join(split_markdown(r) for r in results) + "\n"


def plot_comparison(results: Sequence[SplitComparison], out_path: str | Path) -> Path:
    """One row of panels per split: SR and SPL bars per agent, and the differences from the
    reference with their 95% intervals as error bars."""
    from harness_adapters.analysis.plotting import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(len(results), 2, figsize=(11, 3.6 * len(results)), squeeze=False)
    for (ax_abs, ax_diff), result in zip(axes, results):
        agents = list(result.rows)
        x = np.arange(len(agents))
        paired = paired_metrics(result.dataset)
        width = 0.76 / len(paired)
        offsets = [(k - (len(paired) - 1) / 2) * width for k in range(len(paired))]
        for offset, (column, _) in zip(offsets, paired):
            ax_abs.bar(x + offset, [result.rows[a][column] for a in agents], width, label=column)
        ax_abs.set_xticks(x, agents, rotation=20, ha="right")
        ax_abs.set_title(f"{result.title} ({result.episodes} episodes)")
        ax_abs.legend()
        others = [a for a in agents if a in result.paired]
        xo = np.arange(len(others))
        for offset, (column, _) in zip(offsets, paired):
            ivs = [result.paired[a][column] for a in others]
            diffs = np.array([iv.diff for iv in ivs])
            errors = np.array([[iv.diff - iv.low for iv in ivs], [iv.high - iv.diff for iv in ivs]])
            ax_diff.bar(xo + offset, diffs, width, yerr=errors if others else None, capsize=4, label=f"Δ{column}")
        ax_diff.axhline(0.0, color="black", linewidth=0.8)
        ax_diff.set_xticks(xo, others, rotation=20, ha="right")
        ax_diff.set_title(f"difference from {result.reference}, {CONFIDENCE:.0%} interval")
        ax_diff.legend()
    fig.tight_layout()
    out = Path(out_path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def write_outputs(results: Sequence[SplitComparison], folder: str | Path, inputs: Sequence[AgentResults],
                  resamples: int, seed: int) -> dict[str, Path]:
    """``compare.json``, ``compare.md`` and ``compare.png`` in ``folder``."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    paths = {key: out / name for key, name in OUTPUT_FILES.items()}
    payload = {
        "inputs": [{"name": a.name, "split": a.split, "kind": a.kind, "source": str(a.source),
                    "episodes": len(a.episodes), **({} if a.dataset == DEFAULT_DATASET else {"dataset": a.dataset})}
                   for a in inputs],
        "bootstrap": {"resamples": resamples, "seed": seed, "confidence": CONFIDENCE, "unit": "path"},
        "splits": [r.to_dict() for r in results],
    }
    paths["json"].write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    paths["markdown"].write_text(to_markdown(results), encoding="utf-8")
    plot_comparison(results, paths["png"])
    return paths
