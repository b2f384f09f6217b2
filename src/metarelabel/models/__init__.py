"""Learned models of the environment and rewards, as components any method can call (DRaT's per-task dynamics
model, MIER's context-conditioned model, ...).

Each model is a plain ``nn.Module`` with its optimiser in a small owner class; a strategy that uses it trains it in
:meth:`metarelabel.relabel.base.Relabeler.fit` and checkpoints it through its ``state_dict``.
"""

from metarelabel.models.mier_model import ContextModel, MierModel

__all__ = ["ContextModel", "MierModel"]
