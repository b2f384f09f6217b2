"""Agents: the protocol every agent implements (``agents/base.py``) and PEARL's (``agents/pearl.py``).

Nothing is imported here, so that importing one agent module does not import the others.
"""
