"""Learned models of the environment that strategies train for themselves (a per-task dynamics model, ...).

Each model is a plain ``nn.Module`` with its optimiser in a small owner class; the strategy that uses it trains it
in :meth:`metarelabel.relabel.base.Relabeler.fit` and checkpoints it through its ``state_dict``.
"""
