"""``njit`` for BalArm's compiled code: numba's, with a disk cache that recovers from corrupt entries.

numba's on-disk cache (``cache=True``) unpickles each cached function on first use. A truncated or
otherwise corrupt file there (a full disk, a killed writer) makes numba raise ``UnpicklingError`` on
every later run until someone deletes it by hand. Here a cache entry that fails to load is reported once
(with its directory) and compiled afresh; the new compilation overwrites the corrupt entry.
"""
from __future__ import annotations

import warnings

import numba

__all__ = ["njit"]


class _RecoveringCache:
    """Wraps a dispatcher's cache: a failed load counts as a miss, after one warning naming the directory."""

    def __init__(self, inner) -> None:
        self._inner = inner

    def load_overload(self, sig, target_context):
        try:
            return self._inner.load_overload(sig, target_context)
        except Exception as e:  # UnpicklingError, EOFError, ValueError ... from a damaged file
            where = getattr(getattr(self._inner, "_cache_path", None), "__str__", lambda: "?")()
            warnings.warn(f"balarm_env: numba cache entry of {self._inner._name} in {where} is corrupt "
                          f"({type(e).__name__}: {e}); compiling it afresh (it will be overwritten)",
                          RuntimeWarning, stacklevel=2)
            return None

    def __getattr__(self, name):
        return getattr(self._inner, name)


def njit(*args, **kwargs):
    """``numba.njit`` with the same arguments; with ``cache=True`` the cache recovers from corrupt entries."""
    def decorate(fn):
        dispatcher = numba.njit(**kwargs)(fn)
        if kwargs.get("cache") and hasattr(dispatcher, "_cache"):
            dispatcher._cache = _RecoveringCache(dispatcher._cache)
        return dispatcher

    if len(args) == 1 and callable(args[0]):
        return decorate(args[0])
    if args:
        raise TypeError("balarm_env._jit.njit takes the function and keyword arguments (no signatures)")
    return decorate
