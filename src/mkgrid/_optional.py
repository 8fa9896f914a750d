"""Optional dependencies, detected in one place and imported lazily."""

from __future__ import annotations

import importlib
import importlib.util
from functools import cache

__all__ = ["available", "require"]

#: optional module -> the extra of ``pip install mkgrid[...]`` that provides it (numba is a dependency, needed
#: only on interpreters where it cannot be installed: it is then named directly)
EXTRAS = {"skfem": "fem"}


@cache
def available(module: str) -> bool:
    """Whether ``module`` can be imported (without importing it)."""
    return importlib.util.find_spec(module) is not None


def require(module: str):
    """Import an optional module or raise an ImportError naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        how = f"pip install 'mkgrid[{EXTRAS[module]}]'" if module in EXTRAS else f"pip install {module}"
        raise ImportError(f"{module} is needed for this feature: {how}") from exc
