"""Experience containers and per-task replay storage."""

from __future__ import annotations

from metarelabel.data.replay import PooledTaskReplay, TaskReplay
from metarelabel.data.types import (
    Episodes,
    MetaBatch,
    TorchMetaBatch,
    TorchTransitions,
    Transitions,
    context_tensor,
)

__all__ = [
    "Episodes",
    "MetaBatch",
    "PooledTaskReplay",
    "TaskReplay",
    "TorchMetaBatch",
    "TorchTransitions",
    "Transitions",
    "context_tensor",
]
