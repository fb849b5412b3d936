"""Any2Any study harness: cross-embodiment transfer of whole-body tracking policies in JAX/MJX."""

__version__ = "0.1.0"
