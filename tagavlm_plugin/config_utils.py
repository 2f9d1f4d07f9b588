"""Typed configs: YAML files and ``key=value`` overrides mapped onto (nested) dataclasses.

Every error names the offending field by its dotted path (``tagavlm.prompt.layout``) and, for a
file, the file. Dataclasses validate their own values in ``__post_init__`` by raising
:class:`ConfigError` (or ``ValueError``, which is re-raised with the field path).

    cfg = load_config(EvalConfig, "eval_configs/r2r_val_unseen_0.5b.yaml", ["split=val_seen"])
"""
from __future__ import annotations

import dataclasses
import os
import re
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

from .errors import UserInputError

T = TypeVar("T")


class ConfigError(UserInputError, ValueError):
    """A config value, key or file is wrong; the message names it."""


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


_YAML11_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")
"""Exponent notation without a dot (``2e-5``), which PyYAML's YAML 1.1 resolver leaves a string."""


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against type ``tp`` (converting where lossless) or raise ConfigError."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise ConfigError(f"{where}: must not be null")
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of {_type_name(tp)}")
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{where}: {value!r} is not one of {list(allowed)}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return from_dict(tp, value, where)
    if origin in (list, tuple, typing.Sequence) or tp in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple or tp is tuple else out
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        kt, vt = (get_args(tp) or (Any, Any))
        return {_coerce(k, kt, f"{where}.{k}"): _coerce(v, vt, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and _YAML11_FLOAT.fullmatch(value.strip()):
            return float(value)  # YAML 1.1 reads "2e-5" (no dot) as a string; it is a number to every user
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, (str, os.PathLike)):
            raise ConfigError(f"{where}: expected a path, got {value!r}")
        return Path(value)
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def from_dict(cls: type[T], data: dict, where: str = "") -> T:
    """Build dataclass ``cls`` from a mapping; unknown keys and bad values raise ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown config key {prefix}{unknown[0]!s} (known keys of {cls.__name__}: {', '.join(sorted(fields))})"
        )
    kwargs = {}
    for name, value in data.items():
        path = f"{where}.{name}" if where else name
        kwargs[name] = _coerce(value, hints[name], path)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}.{exc}" if where and not str(exc).startswith(where) else str(exc)) from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from None


def to_dict(obj: Any) -> Any:
    """A dataclass (nested) as plain YAML/JSON-able data."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


MAX_YAML_DEPTH = 64
"""Deepest nesting a config may have (the shipped configs nest 3 levels); deeper is refused before
PyYAML's recursive composer could overflow the stack."""
MAX_YAML_NODES = 100_000
"""Most YAML nodes a config may hold *with every alias expanded* (the shipped configs hold ~100):
a "billion laughs" file of 12 lines expands to 10^9 nodes, and everything that later walks the
config (validation, the run's identity, run.json) would walk them all."""


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader with a nesting limit and a budget of expanded nodes (aliases count as the
    size of what they point to), so a hostile or broken config is refused while it is read."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0
        self._expanded = 0
        self._sizes: dict[int, int] = {}

    def _spend(self, nodes: int) -> None:
        self._expanded += nodes
        if self._expanded > MAX_YAML_NODES:
            raise yaml.YAMLError(f"more than {MAX_YAML_NODES:,} values once its aliases are expanded "
                                 "(an alias bomb?); a config is a few hundred values")

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            node = super().compose_node(parent, index)
            size = self._sizes.get(id(node))
            if size is None:  # an alias inside the very node it names
                raise yaml.YAMLError("an alias refers to a value that contains it (a recursive alias)")
            self._spend(size)
            return node
        self._depth += 1
        if self._depth > MAX_YAML_DEPTH:
            raise yaml.YAMLError(f"nested more than {MAX_YAML_DEPTH} levels deep; a config nests a few levels")
        start = self._expanded
        self._spend(1)
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        self._sizes[id(node)] = self._expanded - start
        return node


def safe_load_yaml(text: str) -> Any:
    """``yaml.safe_load`` with :data:`MAX_YAML_DEPTH` and :data:`MAX_YAML_NODES` enforced (a
    ``yaml.YAMLError`` saying which); the result is the same as ``yaml.safe_load`` otherwise."""
    loader = _BoundedLoader(text)
    try:
        return loader.get_single_data()
    except RecursionError:
        raise yaml.YAMLError("nested too deeply") from None
    finally:
        loader.dispose()


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=3"`` -> (["a", "b"], 3); the value is parsed as YAML (``true``, ``1e-5``, ``[1, 2]``)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = safe_load_yaml(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {key}: cannot parse value {raw!r:.80}: {' '.join(str(exc).split())}") from None
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply dotted ``key=value`` overrides to a nested mapping (returns a new mapping)."""
    import copy

    out = copy.deepcopy(data)
    for text in overrides:
        keys, value = parse_override(text)
        node = out
        for k in keys[:-1]:
            child = node.get(k)
            if child is None:
                child = node[k] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"override {text!r}: {k} is not a section")
            node = child
        node[keys[-1]] = value
    return out


def read_yaml(path: str | os.PathLike) -> dict:
    """Read a YAML mapping; a missing file or a non-mapping top level raises ConfigError."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        data = safe_load_yaml(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML: {' '.join(str(exc).split())}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping, got {type(data).__name__}")
    return data


AGENT_OPTIONS_SECTION = "agent_options"
"""Section of an eval config (``eval_configs/*.yaml``) that holds the agent's options."""


def read_agent_options(path: str | os.PathLike | None, overrides: list[str] | None = None) -> dict:
    """The agent options of a YAML file, then ``key=value`` overrides: an eval config's
    :data:`AGENT_OPTIONS_SECTION`, or the whole file when it is a bare options mapping; ``{}`` and
    the overrides alone when ``path`` is ``None``."""
    data = read_yaml(path) if path else {}
    if AGENT_OPTIONS_SECTION in data:
        data = data[AGENT_OPTIONS_SECTION]
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: {AGENT_OPTIONS_SECTION} must be a mapping")
    return apply_overrides(dict(data), list(overrides or []))


def load_config(cls: type[T], path: str | os.PathLike | None = None, overrides: list[str] | None = None,
                base: dict | None = None) -> T:
    """Load ``cls`` from an optional YAML file, then ``base`` values, then ``key=value`` overrides."""
    data: dict = read_yaml(path) if path is not None else {}
    if base:
        data = _deep_merge(data, base)
    data = apply_overrides(data, overrides or [])
    try:
        return from_dict(cls, data)
    except ConfigError as exc:
        if path is not None:
            raise ConfigError(f"{path}: {exc}") from None
        raise


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def check_output_folder(path: str | os.PathLike, what: str, require_empty: bool = False) -> Path:
    """Refuse, before any work is done, an output folder that cannot be written.

    ``path`` may not exist yet (it is not created here); refused are: a path that is a file or lies
    under a file, a folder (or the nearest existing parent) where no entry can be created (read-only,
    no permission) and, with ``require_empty``, a folder that already holds anything. ``what`` names
    the setting in the message (``--output``, ``DST``). Creating and removing a probe folder is the
    only reliable writability test (``os.access`` says yes to root on a read-only mount).
    """
    import tempfile

    target = Path(path)
    if target.exists() and not target.is_dir():
        raise ConfigError(f"{what} {target} is a file, not a folder")
    existing = target
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if existing != target and not existing.is_dir():
        raise ConfigError(f"{what} {target} lies under {existing}, which is a file, not a folder")
    if require_empty and target.is_dir():
        entries = sorted(p.name for p in target.iterdir())
        if entries:
            shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
            raise ConfigError(f"{what} {target} is not empty ({len(entries)} entries: {shown}); "
                              "choose a new or empty folder")
    try:
        probe = tempfile.mkdtemp(prefix=".tagavlm-write-probe-", dir=existing)
    except OSError as exc:
        raise ConfigError(f"{what} {target}: cannot create files in {existing} ({exc.strerror or exc})") from None
    os.rmdir(probe)
    return target


def check_device(device: str) -> str:
    """Refuse a torch device this machine does not have, saying which ones it has.

    torch only notices a missing accelerator when a tensor is first moved (``AssertionError: Torch not
    compiled with CUDA enabled``), i.e. after a checkpoint has been read; this fails first, in words.
    """
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"device: {device!r} is not a torch device ({exc})") from None
    available = ["cpu"]
    if torch.cuda.is_available():
        available += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    if torch.backends.mps.is_available():
        available.append("mps")
    if parsed.type == "cpu":
        return device
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count and (parsed.index is None or parsed.index < count):
            return device
    elif parsed.type == "mps" and "mps" in available:
        return device
    elif parsed.type not in ("cuda", "mps"):
        return device  # other backends (xpu, ...) report their own errors when used
    build = f"torch {torch.__version__}" + ("" if torch.backends.cuda.is_built() else ", built without CUDA")
    raise ConfigError(
        f"device: {device!r} is not available on this machine ({build}; available: {', '.join(available)}); "
        "the shipped 0.5B/7B eval configs set device: cuda: on a CPU machine pass "
        "--set agent_options.device=cpu"
    )
