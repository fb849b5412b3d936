"""Any2Any study harness: cross-embodiment transfer of whole-body tracking policies in JAX/MJX."""

__version__ = "0.1.0"

from study import _quiet

_quiet.install()  # drop MJX's "Failed to import warp" notices (MJX_WARP=1 keeps them; see study/_quiet.py)
