"""Sharded ``tagavlm eval`` under ``torchrun`` / ``accelerate launch``: the process group and the shards.

    torchrun --nproc_per_node 8 -m harness_adapters.cli eval --config eval_configs/r2r_val_unseen_tagavlm_0.5b.yaml
    accelerate launch --num_processes 8 -m harness_adapters.cli eval --config ...

A launcher sets ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK`` (and the rendezvous variables); with
``WORLD_SIZE > 1`` :class:`DistContext` joins a ``gloo`` process group, which only carries small
Python objects here (error messages, finished ids): the episodes themselves never cross
processes. Each rank runs its own shard on its ``LOCAL_RANK`` device and writes its own
``results.rank{r}.jsonl``; rank 0 merges them (see :mod:`.evaluate`).

:func:`shard_items` splits the episodes deterministically, balanced by an estimate of the decisions
each one needs, not by count: the ground-truth path length where the split has one (R2R: about one
decision per hop plus the stop), else the instruction length (R2R averages ~29 words for ~6 hops).
The episodes are lined up scan by scan and cut into equal-cost runs, so a scan's episodes stay on
one rank except where a cut falls inside it (at most ``world_size - 1`` scans), which keeps each
rank's image cache on fewer houses.
"""
from __future__ import annotations

import datetime
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from tagavlm_plugin.config_utils import ConfigError

T = TypeVar("T")
WORLD_SIZE_ENV = "WORLD_SIZE"
RANK_ENV = "RANK"
LOCAL_RANK_ENV = "LOCAL_RANK"
MASTER_ADDR_ENV = "MASTER_ADDR"
MASTER_PORT_ENV = "MASTER_PORT"
LAUNCHER_ENV = (RANK_ENV, MASTER_ADDR_ENV, MASTER_PORT_ENV)
"""What the ``env://`` rendezvous needs besides ``WORLD_SIZE`` (set by ``torchrun`` / ``accelerate launch``)."""
WORDS_PER_DECISION = 5.0
"""Instruction words per decision when a split has no ground truth (R2R: ~29 words, ~6 decisions)."""
GROUP_TIMEOUT_S = 3600
"""How long a rank waits for the others at a barrier (a slow shard of a 7B model can take long)."""


def estimated_decisions(item: dict) -> float:
    """Decisions an episode will take, for balancing: GT hops + the stop, else instruction words / 5."""
    path = item.get("path") or []
    if len(path) > 1:
        return float(len(path))
    words = len(str(item.get("instruction", "")).split())
    return max(1.0, words / WORDS_PER_DECISION)


def shard_items(items: Sequence[dict], world_size: int,
                cost: Callable[[dict], float] = estimated_decisions) -> list[list[dict]]:
    """``world_size`` deterministic shards of ``items`` (each in split order), balanced by ``cost``.

    The episodes are lined up scan by scan (scans in order of first appearance, each scan's
    episodes in split order) and the line is cut where the running cost crosses ``k * total /
    world_size``: every shard is within one episode's cost of a fair share, and at most
    ``world_size - 1`` scans are split between two ranks. The result depends only on ``items``
    and ``world_size``.
    """
    if world_size < 1:
        raise ValueError(f"world_size must be >= 1, got {world_size}")
    order = {item["instr_id"]: k for k, item in enumerate(items)}
    by_scan: dict[str, list[dict]] = {}
    for item in items:
        by_scan.setdefault(item["scan"], []).append(item)
    line = [item for scan_items in by_scan.values() for item in scan_items]
    total = math.fsum(cost(item) for item in line)
    shards: list[list[dict]] = [[] for _ in range(world_size)]
    running = 0.0
    for item in line:
        c = cost(item)
        # The shard whose fair slice holds this episode's midpoint.
        rank = min(int((running + c / 2) * world_size / total), world_size - 1) if total > 0 else 0
        shards[rank].append(item)
        running += c
    return [sorted(shard, key=lambda item: order[item["instr_id"]]) for shard in shards]


@dataclass
class DistContext:
    """This process's place in a launch: ``rank`` of ``world_size`` (1 without a launcher)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    _owns_group: bool = False

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls) -> "DistContext":
        """Read the launcher's variables; join a gloo group when ``WORLD_SIZE > 1``."""
        try:
            world_size = int(os.environ.get(WORLD_SIZE_ENV, "1") or 1)
            rank = int(os.environ.get(RANK_ENV, "0") or 0)
            local_rank = int(os.environ.get(LOCAL_RANK_ENV, "0") or 0)
        except ValueError as exc:
            raise ConfigError(f"{WORLD_SIZE_ENV}/{RANK_ENV}/{LOCAL_RANK_ENV}: not integers ({exc})") from None
        if world_size <= 1:
            return cls()
        missing = [name for name in LAUNCHER_ENV if not os.environ.get(name)]
        if missing:
            raise ConfigError(f"{WORLD_SIZE_ENV}={world_size} says this is one of {world_size} processes, but "
                              f"{', '.join(missing)} {'is' if len(missing) == 1 else 'are'} not set: start sharded "
                              "runs with torchrun or accelerate launch (they set the rendezvous variables), or unset "
                              f"{WORLD_SIZE_ENV} for one process")
        if not 0 <= rank < world_size or not 0 <= local_rank:
            raise ConfigError(f"{RANK_ENV}={rank} / {LOCAL_RANK_ENV}={local_rank}: a rank must be in "
                              f"0..{world_size - 1}")
        import torch.distributed as dist

        owns = False
        if not dist.is_initialized():
            dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=GROUP_TIMEOUT_S))
            owns = True
        return cls(rank=rank, world_size=world_size, local_rank=local_rank, _owns_group=owns)

    def all_gather(self, obj: T) -> list[T]:
        """Every rank's ``obj`` in rank order (``[obj]`` in a single process)."""
        if not self.distributed:
            return [obj]
        import torch.distributed as dist

        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def agree(self, error: BaseException | None) -> None:
        """A barrier that fails everywhere when any rank failed: re-raise here what a rank raised.

        Keeps ranks from waiting forever on a collective after another rank refused its input.
        """
        messages = self.all_gather(None if error is None else str(error))
        if error is not None:
            raise error
        for rank, message in enumerate(messages):
            if message is not None:
                raise ConfigError(f"rank {rank}: {message}")

    def step(self, fn: Callable[[], T]) -> T:
        """``fn()`` on every rank, then :meth:`agree`: all ranks go on, or all raise."""
        try:
            result = fn()
        except Exception as exc:  # noqa: BLE001 - re-raised below, after the others have heard of it
            self.agree(exc)
            raise
        self.agree(None)
        return result

    def close(self) -> None:
        if self._owns_group:
            import torch.distributed as dist

            dist.destroy_process_group()
            self._owns_group = False
