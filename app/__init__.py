"""depthpilot: vision-aided autonomous navigation for PX4 quadrotors.

The pure core (``app.perception``, ``app.planning``, ``app.missions``) takes numpy
arrays and frozen dataclasses and returns them; ``app.runtime`` is the only asyncio
and I/O of the application; ``app.sim`` is a separate peer (fake PX4 + depth camera).
"""

__version__ = "0.1.0"


def _numba_cache_dir(package_dir: str, env: "dict[str, str]") -> "str | None":
    """Where the compiled loops are cached when neither numba's own places can take them, else None.

    numba caches next to the sources, else in the user's cache directory, and
    refuses to compile a cached function when it can write to neither (a read-only
    install with a read-only home, as in some containers). Then ``depthpilot/numba``
    in the user's cache directory is used, or else a directory in the system's
    temporary one. None when ``NUMBA_CACHE_DIR`` is set or the package directory is
    writable.
    """
    import os
    import tempfile

    if env.get("NUMBA_CACHE_DIR") or os.access(package_dir, os.W_OK):
        return None
    home = os.path.expanduser("~")
    cache_home = env.get("XDG_CACHE_HOME") or os.path.join(home, ".cache")
    user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    for d in (os.path.join(cache_home, "depthpilot", "numba"), os.path.join(tempfile.gettempdir(), f"depthpilot-numba-{user}")):
        try:
            os.makedirs(d, exist_ok=True)
        except OSError:
            continue
        if os.access(d, os.W_OK):
            return d
    return None


def _set_numba_cache_dir() -> None:
    import os

    d = _numba_cache_dir(os.path.dirname(os.path.abspath(__file__)), dict(os.environ))
    if d is not None:
        os.environ["NUMBA_CACHE_DIR"] = d


_set_numba_cache_dir()
