"""``tagavlm eval``: run an agent on an R2R split in the built-in harness, resumably.

    tagavlm eval --config eval_configs/baseline_shortest_val_unseen.yaml
    tagavlm eval --agent random --split val_unseen --data-dir $DATA --output runs/random

The output folder holds ``run.json`` (the resolved config), ``results.jsonl`` (one line per
finished episode, appended and flushed as it finishes: ``instr_id``, ``trajectory``, the
submission triples and the episode's metrics), ``metrics.json`` (DUET's keys, rates x100, plus
``official``) and ``submit_{split}.json``. Rerunning into the same folder skips the finished
episodes; a line cut short by a kill is dropped and its episode rerun, and a corrupt line elsewhere
is moved to ``results.rejected.jsonl`` and its episode rerun. When the run's episode set is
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

import argparse
import dataclasses
import hashlib
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagavlm_plugin.config_utils import ConfigError, load_config, to_dict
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
IDENTITY_FIELDS = ("agent", "split", "seed", "max_decisions", "agent_options", "fingerprint")
"""Fields of ``run.json`` that must match to resume into an existing output folder (they change the results)."""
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
GT_RECORD_KEYS = ("metrics", "official")
"""Keys a record must also have on a split with ground truth."""


@dataclass
class EvalConfig:
    """One evaluation run of the built-in harness (YAML file, flags and ``--set key=value``)."""

    agent: str = "shortest"
    """Registered agent name (``shortest``, ``random``, ``stop``, ``tagavlm``, ...)."""
    split: str = "val_unseen"
    """Annotation split: ``{data_dir}/r2r/R2R_{split}.json`` must exist."""
    data_dir: Path | None = None
    """Folder with ``r2r/`` and ``connectivity/``; default ``$TAGAVLM_DATA_DIR``."""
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
        if self.batch_size < 1:
            raise ConfigError(f"batch_size: must be >= 1, got {self.batch_size}")
        if self.max_decisions < 1:
            raise ConfigError(f"max_decisions: must be >= 1, got {self.max_decisions}")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ConfigError(f"max_episodes: must be >= 1 or null, got {self.max_episodes}")
        if self.output is not None:
            check_output_path(self.output)

    def resolved_data_dir(self) -> Path:
        """``data_dir`` or ``$TAGAVLM_DATA_DIR``, checked to hold ``r2r/`` and ``connectivity/``."""
        return resolve_data_dir(self.data_dir)

    def resolved_output(self) -> Path:
        return self.output if self.output is not None else DEFAULT_OUTPUT_ROOT / f"{self.agent}_{self.split}"


@dataclass
class EvalOutcome:
    """What :func:`run_evaluation` returns."""

    output: Path
    episodes: int
    newly_run: int
    metrics: dict[str, Any] | None
    """metrics.json content; ``None`` keys are absent for a split without ground truth."""


def resolve_data_dir(data_dir: str | os.PathLike | None, field: str = "data_dir") -> Path:
    """``data_dir`` or ``$TAGAVLM_DATA_DIR``, checked to hold ``r2r/`` and ``connectivity/``
    (errors name ``field``, the config field or flag the user sets)."""
    if data_dir is None:
        env = os.environ.get(DATA_DIR_ENV)
        if not env:
            raise ConfigError(f"{field}: not set; pass --data-dir DIR or set {DATA_DIR_ENV}")
        data_dir = env
    data_dir = Path(data_dir)
    for sub in ("r2r", "connectivity"):
        if not (data_dir / sub).is_dir():
            raise ConfigError(f"{field}: {data_dir / sub} not found (expected a folder with r2r/ and connectivity/)")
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
                     options: Any = None) -> dict:
    """What determines the results besides the config fields: see the module docstring."""
    ids = hashlib.sha256("\n".join(item["instr_id"] for item in items).encode()).hexdigest()
    conn = hashlib.sha256()
    for path in connectivity_files:
        conn.update(f"{path.name}\0{_sha256_file(path)}\n".encode())
    return {
        "annotations": annotations.name,
        "annotations_sha256": _sha256_file(annotations),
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
        if key == "fingerprint" and isinstance(stored.get(key), dict):
            for sub in sorted(set(mine[key]) | set(stored[key])):
                if mine[key].get(sub) != stored[key].get(sub):
                    diffs.append((f"fingerprint.{sub}", stored[key].get(sub), mine[key].get(sub)))
        elif mine[key] != stored.get(key):
            diffs.append((key, stored.get(key), mine[key]))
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


def _summary_table(metrics: dict[str, Any]) -> str:
    cols = [("TL", "lengths"), ("NE", "nav_error"), ("OSR", "oracle_sr"), ("SR", "sr"), ("SPL", "spl"),
            ("nDTW", "nDTW"), ("SDTW", "SDTW"), ("CLS", "CLS"), ("steps", "action_steps")]
    header = f"agent {metrics['agent']} | split {metrics['split']} | episodes {metrics['episodes']}"
    if "sr" not in metrics:
        return header + "\n(no ground truth in this split: submission file written, no metrics)"
    names = " ".join(f"{name:>7}" for name, _ in cols)
    values = " ".join(f"{metrics[key]:7.2f}" for _, key in cols)
    off = metrics["official"]
    official = (f"official: SR {off['success_rate']:.4f}  OSR {off['oracle_rate']:.4f}  SPL {off['spl']:.4f}  "
                f"NE {off['nav_error']:.3f}  TL {off['length']:.3f}")
    return "\n".join([header, names, values, official])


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
    """Everything a run checks before it writes: config, data, episode selection, identity."""

    data_dir: Path
    output: Path
    env: Any
    items: list[dict]
    has_gt: bool
    fingerprint: dict
    identity: dict


def _prepare(cfg: EvalConfig) -> _Prepared:
    from .agents import validate_agent_options
    from .connectivity import Connectivity
    from .env import R2RBatchEnv
    from .episodes import load_episodes, split_file

    # The agent and its option names first: a bad key is refused before any file is read or hashed.
    options = validate_agent_options(cfg.agent, cfg)
    data_dir = cfg.resolved_data_dir()
    output = check_output_path(cfg.resolved_output())
    connectivity = Connectivity(data_dir)
    episodes = load_episodes(data_dir, cfg.split, connectivity, cfg.allow_non_walk_gt)
    env = R2RBatchEnv(data_dir, cfg.split, batch_size=cfg.batch_size, connectivity=connectivity, episodes=episodes)
    items = env.data if cfg.max_episodes is None else env.data[:cfg.max_episodes]
    has_gt = all(item["instr_id"] in env.gt_trajs for item in items)
    fingerprint = data_fingerprint(cfg, split_file(data_dir, cfg.split), _connectivity_files(data_dir, items), items,
                                   options)
    return _Prepared(data_dir, output, env, items, has_gt, fingerprint, _identity(cfg, fingerprint))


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
    with ground truth, metrics equal to those rescored from it. Edited records (failures turned to
    successes) or records scored on other data are named instead of folded in."""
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
    if instr_id not in prep.env.gt_trajs:
        return
    try:
        rescored = _scores(prep.env, instr_id, trajectory, submission)
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"{where}: cannot be rescored ({exc}); delete the line (or the file) to rerun the "
                          "episode") from None
    if {key: record.get(key) for key in rescored} != rescored:
        raise ConfigError(f"{where}: its stored metrics differ from those of its trajectory (an edited record or "
                          "a run scored on other data); delete the line (or the file) to rerun the episode")


def _scores(env: Any, instr_id: str, trajectory: list, submission: list) -> dict:
    """``{"metrics": DUET's episode scores, "official": the official evaluation's}`` of one episode."""
    from .metrics import official_episode_metrics

    scan, gt_path = env.gt_trajs[instr_id]
    graph = env.connectivity.graph(scan)
    return {"metrics": env.eval_item(instr_id, trajectory),
            "official": official_episode_metrics(graph.shortest_distances, graph.is_edge, submission, gt_path)}


def _read_checked(prep: _Prepared, path: Path, required: tuple[str, ...], rank_file: bool) -> ResultsFile:
    """:func:`read_results_file` of ``results.jsonl`` or a rank file, every record re-checked
    (:func:`_check_record`), a rank file's header first (:func:`_check_rank_header`)."""
    known = {item["instr_id"] for item in prep.items}
    if rank_file and path.is_file():
        _check_rank_header(path, prep.identity)
    found = read_results_file(path, known, required, header=RANK_HEADER_KEY if rank_file else None)
    for record in found.done.values():
        _check_record(prep, path, record)
    return found


def _fold_rank_files(prep: _Prepared, required: tuple[str, ...]) -> dict[str, dict]:
    """Rank 0 at the start of a run: every finished record of ``results.jsonl`` and of the rank files.

    Rank files left by an earlier sharded run (finished or killed, any number of ranks) are merged
    into ``results.jsonl`` (split order) and removed, so a run written by N processes resumes with M.
    Only rank files of this run (their header names its identity) are folded, and every record is
    re-checked against its trajectory first (:func:`_check_record`).
    """
    results_path = prep.output / RESULTS_FILE
    found = _read_checked(prep, results_path, required, rank_file=False)
    rejected = found.rejected
    done = found.done
    leftovers = _rank_files(prep.output)
    for path in leftovers:
        part = _read_checked(prep, path, required, rank_file=True)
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


def _score(env: Any, result: Any) -> dict:
    """The ``results.jsonl`` record of one finished episode (metrics where the split has ground truth)."""
    line = result.to_json()
    if result.instr_id in env.gt_trajs:
        line.update(_scores(env, result.instr_id, result.trajectory, result.submission))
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
    from tqdm import tqdm

    from .agents import build_agent
    from .metrics import aggregate, aggregate_official
    from .run_folder import verify_holder
    from .runner import run_episodes
    from .sharding import shard_items
    from .submission import build_submission, write_submission

    prep = ctx.step(lambda: _prepare(cfg))
    folder = ctx.step(lambda: open_run_folder(prep.output, RUN_KIND, RUN_MARKERS, lock=ctx.is_main))
    try:
        holder = ctx.all_gather(folder.holder)[0]
        ctx.step(lambda: None if ctx.is_main else verify_holder(prep.output, holder))
        ctx.step(lambda: _check_resume_identity(prep.output, prep.identity) if ctx.is_main else None)
        if ctx.distributed:
            _use_local_device(ctx.local_rank)

        def make_agent():
            agent = build_agent(cfg.agent, cfg, prep.env)
            if agent.requires_privileged and not prep.has_gt:
                raise ConfigError(f"agent: {cfg.agent!r} needs the ground truth (it reads the goal), but split "
                                  f"{cfg.split} has no ground-truth paths; run it on a split with paths")
            return agent

        agent = ctx.step(make_agent)
        # An agent with a compatibility profile (TagaVLM: compat + every switch) reports it resolved.
        report = getattr(agent, "fidelity_report", None)
        fidelity = report() if callable(report) else None
        required = RECORD_KEYS + (GT_RECORD_KEYS if prep.has_gt else ())

        def start() -> dict[str, dict]:
            if not ctx.is_main:
                return {}
            folded = _fold_rank_files(prep, required)  # refuses foreign or edited records before any write
            record = to_dict(cfg)
            record["data_dir"] = str(prep.data_dir)
            record["output"] = str(prep.output)
            record["fingerprint"] = prep.fingerprint
            if fidelity is not None:
                record["fidelity"] = fidelity
            write_json_atomic(prep.output / RUN_FILE, record)
            return folded

        done = ctx.step(start)
        finished = set(ctx.all_gather(sorted(done))[0])
        todo = [item for item in prep.items if item["instr_id"] not in finished]
        mine = shard_items(todo, ctx.world_size)[ctx.rank] if ctx.distributed else todo
        own_path = prep.output / (RANK_RESULTS_FILE.format(rank=ctx.rank) if ctx.distributed else RESULTS_FILE)
        label = f"{cfg.agent} {cfg.split}" + (f" rank 0/{ctx.world_size}" if ctx.distributed else "")

        def run_shard() -> None:
            log = AppendLog(own_path, header=rank_file_header(prep.identity) if ctx.distributed else None)
            with log, tqdm(total=len(prep.items) if not ctx.distributed else len(mine),
                           initial=len(prep.items) - len(todo) if not ctx.distributed else 0,
                           disable=not cfg.progress or not ctx.is_main, desc=label, unit="ep",
                           file=sys.stderr) as bar:

                def on_result(result) -> None:
                    line = _score(prep.env, result)
                    log.append(json.dumps(line) + "\n")
                    done[result.instr_id] = line
                    bar.update(1)

                run_episodes(prep.env, agent, mine, cfg.max_decisions, on_result)

        ctx.step(run_shard)
        if not ctx.is_main:
            return EvalOutcome(output=prep.output, episodes=len(prep.items), newly_run=len(mine), metrics=None)
        results_path = prep.output / RESULTS_FILE
        if ctx.distributed:
            for path in _rank_files(prep.output):
                done.update(_read_checked(prep, path, required, rank_file=True).done)
        ordered = [done[item["instr_id"]] for item in prep.items]
        canonical = _results_text(ordered).encode("utf-8")
        if not results_path.is_file() or results_path.read_bytes() != canonical:  # split order, whatever happened
            write_bytes_atomic(results_path, canonical)
        for path in _rank_files(prep.output):
            path.unlink()
        submission_path = write_submission(prep.output / SUBMISSION_FILE.format(split=cfg.split),
                                           build_submission(ordered), prep.env.data, prep.env.connectivity,
                                           require_all=cfg.max_episodes is None)
        metrics: dict[str, Any] = {"agent": cfg.agent, "split": cfg.split, "episodes": len(ordered)}
        if prep.has_gt:
            metrics.update(aggregate([r["metrics"] for r in ordered]))
            metrics["official"] = aggregate_official([r["official"] for r in ordered])
        if fidelity is not None:
            metrics["fidelity"] = fidelity
        write_json_atomic(prep.output / METRICS_FILE, metrics)
    finally:
        folder.release()
    print(_summary_table(metrics), file=stream)
    print(f"wrote {results_path}, {prep.output / METRICS_FILE} and {submission_path}", file=stream)
    return EvalOutcome(output=prep.output, episodes=len(ordered), newly_run=len(todo),
                       metrics=metrics if prep.has_gt else None)


def _use_local_device(local_rank: int) -> None:
    """Make ``cuda`` mean this rank's GPU (``LOCAL_RANK``), so agents built with ``device: cuda`` spread out."""
    import torch

    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank % torch.cuda.device_count())


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """File, then the explicit flags, then ``--set`` overrides (later wins)."""
    base: dict[str, Any] = {}
    for flag, key in (("agent", "agent"), ("split", "split"), ("data_dir", "data_dir"), ("output", "output")):
        value = getattr(args, flag, None)
        if value is not None:
            base[key] = value
    if getattr(args, "no_progress", False):
        base["progress"] = False
    if getattr(args, "allow_non_walk_gt", False):
        base["allow_non_walk_gt"] = True
    return load_config(EvalConfig, args.config, list(args.set or []), base=base)


def _run_command(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    run_evaluation(cfg)
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm eval``."""
    parser = subparsers.add_parser(
        "eval", help="evaluate an agent on an R2R split (built-in harness)",
        description=__doc__.split("\n\n")[0],
        epilog="Config fields: " + ", ".join(f.name for f in dataclasses.fields(EvalConfig)),
    )
    parser.add_argument("--config", type=Path, help="YAML file mapped onto EvalConfig")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config field (repeatable), e.g. --set batch_size=16")
    parser.add_argument("--agent", help="agent name (overrides the config)")
    parser.add_argument("--split", help="split name, e.g. val_unseen")
    parser.add_argument("--data-dir", dest="data_dir", help="folder with r2r/ and connectivity/")
    parser.add_argument("--output", help="output folder (reuse it to resume)")
    parser.add_argument("--no-progress", dest="no_progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--allow-non-walk-gt", dest="allow_non_walk_gt", action="store_true",
                        help="score ground-truth paths that are not walks on the navigation graph")
    parser.set_defaults(func=_run_command)
    return parser
