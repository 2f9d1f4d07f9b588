"""``tagavlm eval``: run an agent on a split of a dataset (R2R, R4R, REVERIE) in the built-in harness, resumably.

    tagavlm eval --config eval_configs/baseline_shortest_val_unseen.yaml
    tagavlm eval --agent random --split val_unseen --data-dir $DATA --output runs/random
    tagavlm eval --dataset reverie --agent shortest --set agent_options.oracle_object=true

The dataset (``--dataset``, :mod:`harness_adapters.datasets`; default ``r2r``) gives the episodes,
the per-episode scores, their averages, the summary and the submission; the rest is shared.

The output folder holds ``run.json`` (the resolved config), ``results.jsonl`` (one line per
finished episode, appended and flushed as it finishes: ``instr_id``, ``trajectory``, the
submission triples and the episode's metrics), ``metrics.json`` (the dataset's averages: on R2R
DUET's keys, rates x100, plus ``official``) and ``submit_{split}.json``. Rerunning into the same
folder skips the finished episodes; a line cut short by a kill is dropped and its episode rerun, and
a corrupt line elsewhere is moved to ``results.rejected.jsonl`` and its episode rerun. When the run's episode set is
complete, ``results.jsonl`` is left in split order, so its bytes do not depend on interruptions.

Run integrity: the folder is locked for the whole run (:mod:`.run_folder`: a second process is
refused with the holder's PID) and ``run.json`` records the run's identity, the config fields
that change results plus a data *fingerprint* (SHA-256 of the annotation file and of the
connectivity files read, the selected episode ids, and the identity of every file or folder named
in ``agent_options``: checkpoint, image store...). A rerun whose identity differs in any field is
refused naming the field, so records of two runs never mix and ``metrics.json`` /
``submit_{split}.json`` (written atomically) always cover the run's whole episode set. The whole
split is validated before the first episode (:func:`.episodes.load_episodes_file`).

Sharded (:mod:`.sharding`): ``torchrun --nproc_per_node N -m harness_adapters.cli eval ...`` or
``accelerate launch --num_processes N -m harness_adapters.cli eval ...`` gives each rank a shard of
the episodes still to run; each appends to its own ``results.rank{r}.jsonl``, and rank 0 merges
them into the files above, byte-identical to a single-process run. A folder written by N
processes resumes with any number (the rank files of a killed run are folded in at the start).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagavlm_plugin.config_utils import ConfigError, to_dict
from tagavlm_plugin.constants import MAX_DECISIONS
from tagavlm_plugin.errors import parse_json_line, writing

from .run_folder import check_output_path, open_run_folder, write_bytes_atomic, write_json_atomic

DATA_DIR_ENV = "TAGAVLM_DATA_DIR"
RUN_FILE = "run.json"
RESULTS_FILE = "results.jsonl"
REJECTED_FILE = "results.rejected.jsonl"
RANK_RESULTS_FILE = "results.rank{rank}.jsonl"
"""Each rank's own records in a sharded run (merged into ``results.jsonl`` by rank 0)."""
RANK_RESULTS_GLOB = "results.rank*.jsonl"
RANK_HEADER_KEY = "rank_file_of_run"
"""A rank file's first line is ``{"rank_file_of_run": <SHA-256 of the run's identity>}``."""
METRICS_FILE = "metrics.json"
SUBMISSION_FILE = "submit_{split}.json"
DEFAULT_OUTPUT_ROOT = Path("runs")
IDENTITY_FIELDS = ("dataset", "agent", "split", "seed", "max_decisions", "agent_options", "fingerprint")
"""Fields of ``run.json`` that must match to resume into an existing output folder (they change the results)."""
IDENTITY_DEFAULTS = {"dataset": "r2r"}
"""Identity fields a folder written before they existed lacks, and the value it ran with."""
RUN_KIND = "eval"
RUN_MARKERS = (RUN_FILE, RESULTS_FILE)
"""Files only an eval run writes: a non-empty folder without them (or our lock) is refused."""
HASH_CHUNK_BYTES = 1 << 20
SAMPLE_BYTES = 1 << 20
"""Bytes hashed from each end of a large file named in ``agent_options`` (weights are GBs)."""
CONTENT_SUFFIXES = (".json", ".yaml", ".yml", ".txt", ".model", ".safetensors", ".bin", ".pt", ".npy", ".index")
"""Files of a folder in ``agent_options`` whose content (sampled) enters the fingerprint; others by name and size."""
HASH_SHOWN = 12
"""Hex digits of a digest shown in an identity mismatch message."""
RECORD_KEYS = ("instr_id", "trajectory", "submission")
"""Keys every ``results.jsonl`` record must have (else the line is rejected and its episode rerun)."""


@dataclass
class EvalConfig:
    """One evaluation run of the built-in harness (YAML file, flags and ``--set key=value``)."""

    agent: str = "shortest"
    """Registered agent name (``shortest``, ``random``, ``stop``, ``tagavlm``, ...)."""
    dataset: str = "r2r"
    """Registered dataset (``r2r``, ``r4r``, ``reverie``): its files, metrics and submission."""
    split: str = "val_unseen"
    """Annotation split of the dataset, e.g. ``{data_dir}/r2r/R2R_{split}.json``."""
    data_dir: Path | None = None
    """Folder with the dataset's folder (``r2r/``, ``r4r/``, ``reverie/``) and ``connectivity/``; default
    ``$TAGAVLM_DATA_DIR``."""
    output: Path | None = None
    """Output folder; default ``runs/{agent}_{split}``. Reusing it resumes the run."""
    batch_size: int = 8
    """Episodes stepped together (the agent's ``act_batch`` size); does not change results."""
    max_decisions: int = MAX_DECISIONS
    """Decision budget per episode (DUET: 15); the last decision is a forced stop."""
    max_episodes: int | None = None
    """Run only the first N episodes of the split (smoke tests); ``None`` = all."""
    seed: int = 0
    """Seed for stochastic agents (the random baseline)."""
    allow_non_walk_gt: bool = False
    """Score ground-truth paths that are not walks on the graph (R2R's all are; refused by default)."""
    agent_options: dict[str, Any] = field(default_factory=dict)
    """Options for the agent, validated by its factory (e.g. ``agent_options.max_moves``)."""
    progress: bool = True
    """Show a tqdm progress bar."""

    def __post_init__(self) -> None:
        if not self.agent:
            raise ConfigError("agent: must be a non-empty agent name")
        if not self.split:
            raise ConfigError("split: must be a non-empty split name")
        from .episodes import check_split_name

        try:
            check_split_name(self.split)  # checked again where it becomes a file name; here before any data is read
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        from ..datasets import get_dataset

        get_dataset(self.dataset)  # an unknown name is refused before anything else
        if self.batch_size < 1:
            raise ConfigError(f"batch_size: must be >= 1, got {self.batch_size}")
        if self.max_decisions < 1:
            raise ConfigError(f"max_decisions: must be >= 1, got {self.max_decisions}")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ConfigError(f"max_episodes: must be >= 1 or null, got {self.max_episodes}")
        if self.output is not None:
            check_output_path(self.output)

    def resolved_data_dir(self) -> Path:
        """``data_dir`` or ``$TAGAVLM_DATA_DIR``, checked to hold the dataset's folder and ``connectivity/``."""
        from ..datasets import get_dataset

        return resolve_data_dir(self.data_dir, subdir=get_dataset(self.dataset).data_subdir)

    def resolved_output(self) -> Path:
        if self.output is not None:
            return self.output
        prefix = "" if self.dataset == "r2r" else f"{self.dataset}_"
        return DEFAULT_OUTPUT_ROOT / f"{prefix}{self.agent}_{self.split}"


@dataclass
class EvalOutcome:
    """What :func:`run_evaluation` returns."""

    output: Path
    episodes: int
    newly_run: int
    metrics: dict[str, Any] | None
    """metrics.json content; ``None`` keys are absent for a split without ground truth."""


def resolve_data_dir(data_dir: str | os.PathLike | None, field: str = "data_dir", subdir: str = "r2r") -> Path:
    """``data_dir`` or ``$TAGAVLM_DATA_DIR``, checked to hold ``subdir`` (the dataset's folder: ``r2r``,
    ``r4r``, ``reverie``) and ``connectivity/`` (errors name ``field``, the config field or flag the user sets)."""
    if data_dir is None:
        env = os.environ.get(DATA_DIR_ENV)
        if not env:
            raise ConfigError(f"{field}: not set; pass --data-dir DIR or set {DATA_DIR_ENV}")
        data_dir = env
    data_dir = Path(data_dir)
    for sub in (subdir, "connectivity"):
        if not (data_dir / sub).is_dir():
            raise ConfigError(f"{field}: {data_dir / sub} not found (expected a folder with {subdir}/ and "
                              "connectivity/)")
    return data_dir


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(HASH_CHUNK_BYTES), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _sampled_sha256(path: Path) -> str:
    """SHA-256 of a file's size and of its first and last :data:`SAMPLE_BYTES` (whole file when small)."""
    size = path.stat().st_size
    if size <= 2 * SAMPLE_BYTES:
        return _sha256_file(path)
    digest = hashlib.sha256(str(size).encode())
    with path.open("rb") as fh:
        digest.update(fh.read(SAMPLE_BYTES))
        fh.seek(size - SAMPLE_BYTES)
        digest.update(fh.read(SAMPLE_BYTES))
    return digest.hexdigest()


def path_identity(path: Path) -> str:
    """A cheap content identity of a checkpoint / image store / tokenizer file or folder."""
    if path.is_file():
        return _sampled_sha256(path)
    digest = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        rel = f.relative_to(path).as_posix()
        content = _sampled_sha256(f) if f.suffix in CONTENT_SUFFIXES else ""
        digest.update(f"{rel}\0{f.stat().st_size}\0{content}\n".encode())
    return digest.hexdigest()


def _option_paths(options: Any, prefix: str = "agent_options") -> dict[str, str]:
    """Identities of the files and folders the agent's options name.

    ``options`` validated by the agent's registered validator (a dataclass): only its ``Path``
    values, the paths the agent uses (a string such as a note naming ``/usr`` is not walked). A
    raw mapping (an agent registered without a validator): every string naming an existing path.
    """
    found: dict[str, str] = {}
    if dataclasses.is_dataclass(options) and not isinstance(options, type):
        for f in dataclasses.fields(options):
            found.update(_used_paths(getattr(options, f.name), f"{prefix}.{f.name}"))
    elif isinstance(options, dict):
        for key, value in options.items():
            found.update(_option_paths(value, f"{prefix}.{key}"))
    elif isinstance(options, (list, tuple)):
        for k, value in enumerate(options):
            found.update(_option_paths(value, f"{prefix}[{k}]"))
    elif isinstance(options, (str, Path)) and str(options) and Path(options).exists():
        found[prefix] = path_identity(Path(options))
    return found


def _used_paths(value: Any, prefix: str) -> dict[str, str]:
    """The ``Path`` values under one field of validated options (nested dataclasses and lists)."""
    if isinstance(value, Path):
        return {prefix: path_identity(value)} if str(value) and value.exists() else {}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _option_paths(value, prefix)
    found: dict[str, str] = {}
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    for key, item in items:
        found.update(_used_paths(item, f"{prefix}.{key}" if isinstance(value, dict) else f"{prefix}[{key}]"))
    return found


def data_fingerprint(cfg: EvalConfig, annotations: Path, connectivity_files: list[Path], items: list[dict],
                     options: Any = None, other_files: Sequence[Path] = ()) -> dict:
    """What determines the results besides the config fields: see the module docstring.
    ``other_files``: the dataset's files besides the annotations (REVERIE's ``BBoxes.json``)."""
    ids = hashlib.sha256("\n".join(item["instr_id"] for item in items).encode()).hexdigest()
    conn = hashlib.sha256()
    for path in connectivity_files:
        conn.update(f"{path.name}\0{_sha256_file(path)}\n".encode())
    extra = {f"{path.name}_sha256": _sha256_file(path) for path in other_files}
    return {
        "annotations": annotations.name,
        "annotations_sha256": _sha256_file(annotations),
        **extra,
        "connectivity_sha256": conn.hexdigest(),
        "connectivity_files": len(connectivity_files),
        "max_episodes": cfg.max_episodes,
        "episodes": len(items),
        "episode_ids_sha256": ids,
        "agent_files": _option_paths(to_dict(cfg.agent_options) if options is None else options),
    }


def _identity(cfg: EvalConfig, fingerprint: dict) -> dict:
    out = {name: to_dict(getattr(cfg, name)) for name in IDENTITY_FIELDS if name != "fingerprint"}
    out["fingerprint"] = fingerprint
    return out


def _short(value: Any) -> str:
    """``repr`` of a value for an identity message; a SHA-256 hex digest is cut to its first 12 digits."""
    if isinstance(value, str) and len(value) == len(hashlib.sha256().hexdigest()):
        return repr(value[:HASH_SHOWN] + "...")
    return repr(value)


def _check_resume_identity(output: Path, mine: dict) -> None:
    run_file = output / RUN_FILE
    if not run_file.is_file():
        return
    try:
        stored = json.loads(run_file.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{run_file}: not valid JSON ({exc}); delete the output folder or choose another "
                          "--output") from None
    if not isinstance(stored, dict):
        raise ConfigError(f"{run_file}: expected an object; delete the output folder or choose another --output")
    diffs: list[tuple[str, Any, Any]] = []
    for key in IDENTITY_FIELDS:
        theirs = stored.get(key, IDENTITY_DEFAULTS.get(key))
        if key == "fingerprint" and isinstance(theirs, dict):
            for sub in sorted(set(mine[key]) | set(theirs)):
                if mine[key].get(sub) != theirs.get(sub):
                    diffs.append((f"fingerprint.{sub}", theirs.get(sub), mine[key].get(sub)))
        elif mine[key] != theirs:
            diffs.append((key, theirs, mine[key]))
    if diffs:
        details = ", ".join(f"{k}: folder has {_short(theirs)}, this run has {_short(ours)}"
                            for k, theirs, ours in diffs)
        raise ConfigError(
            f"output {output} holds a different run ({details}); refusing to mix results. "
            "Choose another --output or delete the folder."
        )


class AppendLog:
    """``results.jsonl`` (or a rank file) opened for appending records, one ``os.write`` loop each, no
    buffer: a failed write (a full disk) raises one error naming the file and may leave a torn last
    line, which the next run drops before it reruns that episode (:func:`read_results_file`).
    ``header`` (a rank file's identity line) starts the file anew."""

    def __init__(self, path: Path, header: str | None = None) -> None:
        self.path = path
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if header is not None else os.O_APPEND)
        with writing(path):
            self._fd = os.open(path, flags, 0o644)
        if header is not None:
            self.append(header)

    def append(self, text: str) -> None:
        view = memoryview(text.encode("utf-8"))
        with writing(self.path):
            while view:
                view = view[os.write(self._fd, view):]

    def close(self) -> None:
        os.close(self._fd)

    def __enter__(self) -> "AppendLog":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@dataclass
class ResultsFile:
    """What :func:`read_results_file` found: the good records and the lines it moved aside."""

    done: dict[str, dict]
    rejected: int = 0
    truncated_tail: bool = False


def read_results_file(path: Path, known_ids: set[str] | None = None,
                      required_keys: tuple[str, ...] = ("instr_id",), header: str | None = None) -> ResultsFile:
    """Finished episodes of ``results.jsonl`` keyed by ``instr_id``; repairs the file.

    A last line cut short by a kill is removed (its episode will be rerun). A broken line
    anywhere else (not JSON, not an object, a missing key of ``required_keys``) is moved to
    ``results.rejected.jsonl`` next to it and its episode is rerun; the good records stay. An
    ``instr_id`` outside ``known_ids`` means the file belongs to another run: ValueError. With
    ``header``, a first line that is an object with that key is the file's header (kept, not a record).
    """
    if not path.is_file():
        return ResultsFile({})
    raw = path.read_bytes()
    *complete, remainder = raw.split(b"\n")
    out = ResultsFile({})
    good: list[bytes] = []
    bad: list[bytes] = []

    def parse(line: bytes, n: int) -> dict | None:
        try:
            record = parse_json_line(line)
        except ValueError:
            return None
        if not isinstance(record, dict) or not isinstance(record.get("instr_id"), str):
            return None
        if known_ids is not None and record["instr_id"] not in known_ids:
            raise ValueError(f"{path}: line {n}: instr_id {record['instr_id']!r} is not an episode of this run")
        return None if any(k not in record for k in required_keys) else record

    for n, line in enumerate(complete, start=1):
        if not line.strip():
            continue
        if n == 1 and header is not None and line.lstrip().startswith(b"{"):
            try:
                first = parse_json_line(line)
            except ValueError:
                first = None
            if isinstance(first, dict) and header in first:
                good.append(line)
                continue
        record = parse(line, n)
        if record is None:
            if n == len(complete) and not remainder.strip():
                out.truncated_tail = True  # cut short right at its newline: a truncated tail
                continue
            bad.append(line)
            continue
        if record["instr_id"] not in out.done:
            out.done[record["instr_id"]] = record
            good.append(line)
    if remainder.strip():
        record = parse(remainder, len(complete) + 1)
        if record is not None and record["instr_id"] not in out.done:
            out.done[record["instr_id"]] = record
            good.append(remainder)
        elif record is None:
            out.truncated_tail = True
    if bad:
        rejected_path = path.with_name(REJECTED_FILE)
        with writing(rejected_path), rejected_path.open("ab") as fh:
            fh.write(b"".join(line + b"\n" for line in bad))
        out.rejected = len(bad)
    repaired = b"".join(line + b"\n" for line in good)
    if repaired != raw:
        write_bytes_atomic(path, repaired)
    return out


def read_results(path: Path, known_ids: set[str] | None = None) -> dict[str, dict]:
    """The records of :func:`read_results_file` (the file repaired the same way)."""
    return read_results_file(path, known_ids).done


def _summary_table(metrics: dict[str, Any], dataset: Any) -> str:
    """The lines ``tagavlm eval`` prints: a header, then the dataset's table (:meth:`Dataset.summary_lines`)."""
    shown = "" if dataset.name == "r2r" else f"dataset {dataset.name} | "
    header = f"{shown}agent {metrics['agent']} | split {metrics['split']} | episodes {metrics['episodes']}"
    if not any(key in metrics for _, key in dataset.summary_columns):
        return header + "\n(no ground truth in this split: submission file written, no metrics)"
    return "\n".join([header, *dataset.summary_lines(metrics)])


def _connectivity_files(data_dir: Path, items: list[dict]) -> list[Path]:
    """The connectivity files a run over ``items`` reads: ``scans.txt`` and one file per scan."""
    from .connectivity import CONNECTIVITY_SUFFIX, SCANS_FILENAME, connectivity_dir

    folder = connectivity_dir(data_dir)
    scans = sorted({item["scan"] for item in items})
    return [folder / SCANS_FILENAME] + [folder / f"{scan}{CONNECTIVITY_SUFFIX}" for scan in scans]


def _results_text(records: list[dict]) -> str:
    return "".join(json.dumps(r) + "\n" for r in records)


@dataclass
class _Prepared:
    """Everything a run checks before it writes: config, dataset, data, episode selection, identity."""

    data_dir: Path
    output: Path
    dataset: Any
    env: Any
    items: list[dict]
    has_gt: bool
    fingerprint: dict
    identity: dict

    @property
    def required(self) -> tuple[str, ...]:
        """Keys every record of this run must have (else its line is rejected and the episode rerun)."""
        return RECORD_KEYS + (self.dataset.gt_record_keys if self.has_gt else ())


def _prepare(cfg: EvalConfig) -> _Prepared:
    from ..datasets import get_dataset
    from .agents import validate_agent_options
    from .connectivity import Connectivity
    from .env import R2RBatchEnv

    # The agent and its option names first: a bad key is refused before any file is read or hashed.
    options = validate_agent_options(cfg.agent, cfg)
    dataset = get_dataset(cfg.dataset)
    data_dir = cfg.resolved_data_dir()
    output = check_output_path(cfg.resolved_output())
    connectivity = Connectivity(data_dir)
    episodes = dataset.load(data_dir, cfg.split, connectivity, cfg.allow_non_walk_gt)
    extra = {"object_boxes": dataset.object_boxes(data_dir)} if dataset.grounding else {}
    env = R2RBatchEnv(data_dir, cfg.split, batch_size=cfg.batch_size, connectivity=connectivity, episodes=episodes,
                      **extra)
    items = env.data if cfg.max_episodes is None else env.data[:cfg.max_episodes]
    has_gt = all(dataset.has_gt(item) for item in items)
    annotations, *other_files = dataset.data_files(data_dir, cfg.split)
    fingerprint = data_fingerprint(cfg, annotations, _connectivity_files(data_dir, items), items, options,
                                   other_files)
    return _Prepared(data_dir, output, dataset, env, items, has_gt, fingerprint, _identity(cfg, fingerprint))


def _rank_files(output: Path) -> list[Path]:
    return sorted(output.glob(RANK_RESULTS_GLOB))


def run_digest(identity: dict) -> str:
    """SHA-256 of a run's identity (the ``run.json`` fields :data:`IDENTITY_FIELDS`, fingerprint
    included): what a rank file's header names, so only this run's rank files are folded in."""
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode("utf-8")).hexdigest()


def rank_file_header(identity: dict) -> str:
    """The first line of a ``results.rank{r}.jsonl`` (:data:`RANK_HEADER_KEY`: the run's digest)."""
    return json.dumps({RANK_HEADER_KEY: run_digest(identity)}) + "\n"


def _check_rank_header(path: Path, identity: dict) -> None:
    """Refuse a rank file that another run wrote (or one without the header a rank writes first)."""
    with path.open("rb") as fh:
        first = fh.readline()
    if not first.endswith(b"\n"):
        return  # empty, or killed before its header was whole: it holds no record
    try:
        header = parse_json_line(first)
    except ValueError:
        header = None
    theirs = header.get(RANK_HEADER_KEY) if isinstance(header, dict) else None
    if theirs != run_digest(identity):
        what = f"run {_short(theirs)}" if isinstance(theirs, str) else "no run identity (no header line)"
        raise ConfigError(f"{path}: a rank file of another run ({what}; this run is "
                          f"{_short(run_digest(identity))}); refusing to fold its records in. Delete it to rerun "
                          "its episodes, or choose another --output")


def _check_record(prep: _Prepared, path: Path, record: dict) -> None:
    """Refuse a finished record unless it is what this run would have written for its trajectory: a
    walk from the episode's start along graph edges (the submission the same walk) and, on a split
    with ground truth, scores equal to those the dataset gives it (:meth:`Dataset.score`). Edited
    records (failures turned to successes) or records scored on other data are named instead of
    folded in."""
    from .submission import SubmissionError, check_walk

    instr_id = record["instr_id"]
    where = f"{path}: instr_id {instr_id}"
    item = prep.env.by_instr_id[instr_id]
    graph = prep.env.connectivity.graph(item["scan"])
    trajectory, submission = record["trajectory"], record["submission"]
    try:
        if not isinstance(trajectory, list) or not all(isinstance(step, list) for step in trajectory):
            raise SubmissionError("trajectory must be [[start], [viewpoints...], ...]")
        path_vps = [vp for step in trajectory for vp in step]
        check_walk(path_vps, item["path"][0], graph, "record", label="trajectory")
        if not isinstance(submission, list) or \
                [t[0] if isinstance(t, list) and t else None for t in submission] != path_vps:
            raise SubmissionError("its submission triples are not the trajectory's viewpoints")
    except SubmissionError as exc:
        raise ConfigError(f"{where}: {exc}; delete the line (or the file) to rerun the episode") from None
    if not prep.dataset.has_gt(item):
        return
    try:
        rescored = prep.dataset.score(prep.env, item, record)
    except (KeyError, ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: cannot be rescored ({exc}); delete the line (or the file) to rerun the "
                          "episode") from None
    if {key: record.get(key) for key in rescored} != rescored:
        raise ConfigError(f"{where}: its stored metrics differ from those of its trajectory (an edited record or "
                          "a run scored on other data); delete the line (or the file) to rerun the episode")


def _read_checked(prep: _Prepared, path: Path, rank_file: bool) -> ResultsFile:
    """:func:`read_results_file` of ``results.jsonl`` or a rank file, every record re-checked
    (:func:`_check_record`), a rank file's header first (:func:`_check_rank_header`)."""
    known = {item["instr_id"] for item in prep.items}
    if rank_file and path.is_file():
        _check_rank_header(path, prep.identity)
    found = read_results_file(path, known, prep.required, header=RANK_HEADER_KEY if rank_file else None)
    for record in found.done.values():
        _check_record(prep, path, record)
    return found


def _fold_rank_files(prep: _Prepared) -> dict[str, dict]:
    """Rank 0 at the start of a run: every finished record of ``results.jsonl`` and of the rank files.

    Rank files left by an earlier sharded run (finished or killed, any number of ranks) are merged
    into ``results.jsonl`` (split order) and removed, so a run written by N processes resumes with M.
    Only rank files of this run (their header names its identity) are folded, and every record is
    re-checked against its trajectory first (:func:`_check_record`).
    """
    results_path = prep.output / RESULTS_FILE
    found = _read_checked(prep, results_path, rank_file=False)
    rejected = found.rejected
    done = found.done
    leftovers = _rank_files(prep.output)
    for path in leftovers:
        part = _read_checked(prep, path, rank_file=True)
        rejected += part.rejected
        for instr_id, record in part.done.items():
            done.setdefault(instr_id, record)
    if rejected:
        print(f"eval: moved {rejected} corrupt line(s) of {results_path} to "
              f"{results_path.with_name(REJECTED_FILE)}; their episodes are rerun", file=sys.stderr)
    if leftovers:
        ordered = [done[item["instr_id"]] for item in prep.items if item["instr_id"] in done]
        write_bytes_atomic(results_path, _results_text(ordered).encode("utf-8"))
        for path in leftovers:
            path.unlink()
    return done


def _score(prep: _Prepared, result: Any) -> dict:
    """The ``results.jsonl`` record of one finished episode (the dataset's scores where it has ground truth)."""
    line = result.to_json()
    item = prep.env.by_instr_id[result.instr_id]
    if prep.dataset.has_gt(item):
        line.update(prep.dataset.score(prep.env, item, line))
    return line


def run_evaluation(cfg: EvalConfig, stream=None) -> EvalOutcome:
    """Run (or resume) ``cfg`` and write the output folder; prints the summary to ``stream``.

    Everything is checked before anything is written: the config, the whole split (every
    problem at once), the output folder (locked for the run) and the resume identity. Under a
    launcher (``WORLD_SIZE > 1``, :mod:`.sharding`) every rank runs one shard and rank 0 merges
    the shards into the same bytes a single process writes; other ranks return ``metrics=None``.
    """
    from .sharding import DistContext

    ctx = DistContext.from_env()
    try:
        return _run_evaluation(cfg, stream if stream is not None else sys.stdout, ctx)
    finally:
        ctx.close()


def _run_evaluation(cfg: EvalConfig, stream: Any, ctx: Any) -> EvalOutcome:
    """The phases of a run, as the training recipe's: prepare (check everything, lock the folder, build
    the agent), start (fold earlier records, write ``run.json``, pick this rank's shard), run the shard,
    merge (rank 0: ``results.jsonl`` in split order), finalize (submission and ``metrics.json``)."""
    prep = ctx.step(lambda: _prepare(cfg))
    folder = ctx.step(lambda: open_run_folder(prep.output, RUN_KIND, RUN_MARKERS, lock=ctx.is_main))
    try:
        run = _start(cfg, ctx, prep, folder)
        ctx.step(lambda: _run_shard(run))
        if not ctx.is_main:
            return EvalOutcome(output=prep.output, episodes=len(prep.items), newly_run=len(run.mine), metrics=None)
        ordered = _merge(run)
        metrics, submission_path = _finalize(run, ordered)
    finally:
        folder.release()
    print(_summary_table(metrics, prep.dataset), file=stream)
    print(f"wrote {prep.output / RESULTS_FILE}, {prep.output / METRICS_FILE} and {submission_path}", file=stream)
    return EvalOutcome(output=prep.output, episodes=len(ordered), newly_run=len(run.todo),
                       metrics=metrics if prep.has_gt else None)


@dataclass
class _Run:
    """A started run: what every later phase reads."""

    cfg: EvalConfig
    ctx: Any
    prep: _Prepared
    agent: Any
    fidelity: dict | None
    done: dict[str, dict]
    """Finished records by ``instr_id`` (rank 0: every rank's, once merged)."""
    todo: list[dict]
    """Episodes no earlier run finished."""
    mine: list[dict]
    """This rank's shard of ``todo``."""


def _build_agent(cfg: EvalConfig, prep: _Prepared) -> Any:
    from .agents import build_agent

    agent = build_agent(cfg.agent, cfg, prep.env)
    if agent.requires_privileged and not prep.has_gt:
        raise ConfigError(f"agent: {cfg.agent!r} needs the ground truth (it reads the goal), but split "
                          f"{cfg.split} has no ground-truth paths; run it on a split with paths")
    return agent


def _start(cfg: EvalConfig, ctx: Any, prep: _Prepared, folder: Any) -> _Run:
    """Check the folder's holder and identity, build the agent, fold earlier records (rank 0), write
    ``run.json`` and pick this rank's shard of the episodes still to run."""
    from .run_folder import verify_holder
    from .sharding import shard_items

    holder = ctx.all_gather(folder.holder)[0]
    ctx.step(lambda: None if ctx.is_main else verify_holder(prep.output, holder))
    ctx.step(lambda: _check_resume_identity(prep.output, prep.identity) if ctx.is_main else None)
    if ctx.distributed:
        _use_local_device(ctx.local_rank)
    agent = ctx.step(lambda: _build_agent(cfg, prep))
    # An agent with a compatibility profile (TagaVLM: compat + every switch) reports it resolved.
    report = getattr(agent, "fidelity_report", None)
    fidelity = report() if callable(report) else None
    if fidelity is not None and not prep.dataset.grounding:
        # The grounding step's switch means nothing where no episode grounds an object (R2R, R4R):
        # left out, so an R2R run's run.json / metrics.json stay as they were before REVERIE.
        fidelity = {key: value for key, value in fidelity.items() if key != "grounding"}

    def fold_and_record() -> dict[str, dict]:
        if not ctx.is_main:
            return {}
        folded = _fold_rank_files(prep)  # refuses foreign or edited records before any write
        record = to_dict(cfg)
        record["data_dir"] = str(prep.data_dir)
        record["output"] = str(prep.output)
        record["fingerprint"] = prep.fingerprint
        if fidelity is not None:
            record["fidelity"] = fidelity
        write_json_atomic(prep.output / RUN_FILE, record)
        return folded

    done = ctx.step(fold_and_record)
    finished = set(ctx.all_gather(sorted(done))[0])
    todo = [item for item in prep.items if item["instr_id"] not in finished]
    mine = shard_items(todo, ctx.world_size)[ctx.rank] if ctx.distributed else todo
    return _Run(cfg, ctx, prep, agent, fidelity, done, todo, mine)


def _run_shard(run: _Run) -> None:
    """Run this rank's episodes, appending each record as it finishes (rank files under a launcher)."""
    from tqdm import tqdm

    from .runner import run_episodes

    cfg, ctx, prep = run.cfg, run.ctx, run.prep
    own_path = prep.output / (RANK_RESULTS_FILE.format(rank=ctx.rank) if ctx.distributed else RESULTS_FILE)
    label = f"{cfg.agent} {cfg.split}" + (f" rank 0/{ctx.world_size}" if ctx.distributed else "")
    log = AppendLog(own_path, header=rank_file_header(prep.identity) if ctx.distributed else None)
    with log, tqdm(total=len(prep.items) if not ctx.distributed else len(run.mine),
                   initial=len(prep.items) - len(run.todo) if not ctx.distributed else 0,
                   disable=not cfg.progress or not ctx.is_main, desc=label, unit="ep", file=sys.stderr) as bar:

        def on_result(result) -> None:
            line = _score(prep, result)
            log.append(json.dumps(line) + "\n")
            run.done[result.instr_id] = line
            bar.update(1)

        run_episodes(prep.env, run.agent, run.mine, cfg.max_decisions, on_result)


def _merge(run: _Run) -> list[dict]:
    """Rank 0: every rank's records (re-checked) into ``results.jsonl`` in split order, whatever happened."""
    prep = run.prep
    if run.ctx.distributed:
        for path in _rank_files(prep.output):
            run.done.update(_read_checked(prep, path, rank_file=True).done)
    ordered = [run.done[item["instr_id"]] for item in prep.items]
    results_path = prep.output / RESULTS_FILE
    canonical = _results_text(ordered).encode("utf-8")
    if not results_path.is_file() or results_path.read_bytes() != canonical:
        write_bytes_atomic(results_path, canonical)
    for path in _rank_files(prep.output):
        path.unlink()
    return ordered


def _finalize(run: _Run, ordered: list[dict]) -> tuple[dict[str, Any], Path]:
    """The submission (validated by the dataset) and ``metrics.json`` (the dataset's averages)."""
    from .submission import write_submission

    cfg, prep, dataset = run.cfg, run.prep, run.prep.dataset
    entries = [dataset.submission_entry(record) for record in ordered]
    dataset.validate_submission(entries, prep.env.data, prep.env.connectivity, require_all=cfg.max_episodes is None)
    submission_path = write_submission(prep.output / SUBMISSION_FILE.format(split=cfg.split), entries)
    metrics: dict[str, Any] = {"agent": cfg.agent, "split": cfg.split, "episodes": len(ordered)}
    if dataset.name != "r2r":  # R2R's metrics.json keeps its keys (byte-identical to earlier runs)
        metrics["dataset"] = dataset.name
    if prep.has_gt:
        metrics.update(dataset.aggregate(ordered))
    if run.fidelity is not None:
        metrics["fidelity"] = run.fidelity
    write_json_atomic(prep.output / METRICS_FILE, metrics)
    return metrics, submission_path


def _use_local_device(local_rank: int) -> None:
    """Make ``cuda`` mean this rank's GPU (``LOCAL_RANK``), so agents built with ``device: cuda`` spread out."""
    import torch

    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank % torch.cuda.device_count())
