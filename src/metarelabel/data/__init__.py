"""Experience containers and per-task replay storage."""

from __future__ import annotations

from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import (
    Episodes,
    MetaBatch,
    TorchMetaBatch,
    TorchTransitions,
    Transitions,
    context_tensor,
)

__all__ = ["Episodes", "MetaBatch", "TaskReplay", "TorchMetaBatch", "TorchTransitions", "Transitions", "context_tensor"]
