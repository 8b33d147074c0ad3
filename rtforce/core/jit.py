"""numba's ``njit`` for the laws, the drive and the simulator, cached on disk only on request.

Caching is off by default: numba keys a cached function on its own source file only, so a caller
cached before an edit of a law it calls would keep the old law (an upgrade that changes one module
could do the same). ``RTFORCE_NUMBA_CACHE=1`` turns it on where the sources cannot change while
the cache lives: the CI VM, whose cache is on the guest's tmpfs and whose processes would each
compile for ~20 s under the emulated CPU (``NUMBA_CACHE_DIR`` says where the cache goes).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numba

__all__ = ["CACHE_ENV", "njit"]

CACHE_ENV = "RTFORCE_NUMBA_CACHE"
_CACHE = os.environ.get(CACHE_ENV, "") == "1"


def njit(function: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit(function)``, with ``cache=True`` when ``RTFORCE_NUMBA_CACHE=1``."""
    return numba.njit(cache=_CACHE)(function)
