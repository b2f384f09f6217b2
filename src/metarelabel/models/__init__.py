"""Learned models of the task families' dynamics and rewards, as components any method can call."""

from metarelabel.models.mier_model import ContextModel, MierModel

__all__ = ["ContextModel", "MierModel"]
