"""``njit`` for BalArm's compiled code: numba's, with a disk cache that recovers from corrupt entries.

numba's on-disk cache (``cache=True``) unpickles each cached function on first use. A truncated or
otherwise corrupt file there (a full disk, a killed writer) makes numba raise ``UnpicklingError`` on
every later run until someone deletes it by hand. Here a cache entry that fails to load is reported once
(with its directory) and compiled afresh; the new compilation overwrites the corrupt entry.

Where the cache lives is chosen by ``balarm_env/__init__.py`` before any function is compiled
(:func:`usable_cache_dir`); where no directory is writable, :func:`disable_cache` makes ``njit`` compile
without a cache (numba would otherwise fail with "no locator available", or write beside the sources,
into an installed package).
"""
from __future__ import annotations

import os
import pickle
import stat
import tempfile
import warnings
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, TypeVar, overload

import numba

_F = TypeVar("_F", bound=Callable[..., Any])


class JitDecorator(Protocol):
    """What ``njit(**options)`` returns, for the type checker: it keeps the decorated function's signature."""

    def __call__(self, fn: _F, /) -> _F: ...

__all__ = ["njit", "usable_cache_dir", "disable_cache", "CACHE_ENABLED"]

CACHE_ENABLED = True

# What loading a damaged cache entry raises (the index .nbi and the data .nbc are pickles; the data holds
# a serialized library): truncated -> EOFError / UnpicklingError; garbled -> UnpicklingError, ValueError,
# TypeError, KeyError, IndexError, AttributeError, ImportError (a pickled name that does not resolve),
# OverflowError, zlib.error, UnicodeDecodeError (a ValueError); a flipped byte inside the compiled library
# -> RuntimeError ("LLVM bitcode parsing error", from llvmlite); unreadable -> OSError. Anything else
# (KeyboardInterrupt, MemoryError, SystemExit) propagates.
CORRUPT_ENTRY_ERRORS = (pickle.UnpicklingError, EOFError, ValueError, TypeError, KeyError, IndexError,
                        AttributeError, ImportError, OverflowError, zlib.error, RuntimeError, OSError)


def usable_cache_dir(path: Path, private: bool = False) -> bool:
    """True if ``path`` exists or can be created, and a file can be written in it. ``private``: its parent
    is made mode 0700 and must be owned by this user and writable by no one else (a directory under the
    shared temporary directory, where another user could otherwise plant cache files, which are pickles)."""
    try:
        if private:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            st = path.parent.lstat()
            if not stat.S_ISDIR(st.st_mode) or st.st_mode & 0o022 or \
                    (hasattr(os, "getuid") and st.st_uid != os.getuid()):
                return False
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
        return True
    except OSError:
        return False


def disable_cache(reason: str) -> None:
    """Compile every later ``njit(cache=True)`` function without a disk cache, after one warning."""
    global CACHE_ENABLED
    if CACHE_ENABLED:
        warnings.warn(f"balarm_env: {reason}; compiling without numba's cache (each process compiles afresh, "
                      "about a minute; set NUMBA_CACHE_DIR to a writable directory to keep the cache)",
                      RuntimeWarning, stacklevel=3)
    CACHE_ENABLED = False


class _RecoveringCache:
    """Wraps a dispatcher's cache: a failed load counts as a miss, after one warning naming the directory."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner

    def load_overload(self, sig: Any, target_context: Any) -> Any:
        try:
            return self._inner.load_overload(sig, target_context)
        except CORRUPT_ENTRY_ERRORS as e:   # from a damaged file (see CORRUPT_ENTRY_ERRORS)
            where = getattr(getattr(self._inner, "_cache_path", None), "__str__", lambda: "?")()
            warnings.warn(f"balarm_env: numba cache entry of {self._inner._name} in {where} is corrupt "
                          f"({type(e).__name__}: {e}); compiling it afresh (it will be overwritten)",
                          RuntimeWarning, stacklevel=2)
            return None

    def save_overload(self, sig: Any, data: Any) -> Any:
        """numba's save, which reads the index first: a corrupt index (already reported by the load) is
        removed and the save tried once more; if that fails too the function stays compiled, uncached."""
        try:
            return self._inner.save_overload(sig, data)
        except CORRUPT_ENTRY_ERRORS:
            index = getattr(getattr(self._inner, "_cache_file", None), "_index_path", None)
            try:
                if index:
                    os.unlink(index)
                return self._inner.save_overload(sig, data)
            except CORRUPT_ENTRY_ERRORS:
                return None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


# Typed as returning the function itself: the dispatcher numba returns is called like it (its annotations are
# for mypy only; numba compiles from the values it is called with, and ignores them).
@overload
def njit(fn: _F, /) -> _F: ...
@overload
def njit(**kwargs: Any) -> JitDecorator: ...
def njit(*args: Any, **kwargs: Any) -> Any:
    """``numba.njit`` with the same arguments; with ``cache=True`` the cache recovers from corrupt entries."""
    if not CACHE_ENABLED:
        kwargs.pop("cache", None)

    def decorate(fn: Callable[..., Any]) -> Any:
        dispatcher = numba.njit(**kwargs)(fn)
        if kwargs.get("cache") and hasattr(dispatcher, "_cache"):
            dispatcher._cache = _RecoveringCache(dispatcher._cache)
        return dispatcher

    if len(args) == 1 and callable(args[0]):
        return decorate(args[0])
    if args:
        raise TypeError("balarm_env._jit.njit takes the function and keyword arguments (no signatures)")
    return decorate
