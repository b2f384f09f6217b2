"""The library version (one place: ``metarelabel.__version__``, ``--version`` and ``meta.json`` read it)."""

__version__ = "0.1.0"
