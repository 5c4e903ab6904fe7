"""Where the compiled loops are cached on a read-only install."""

from __future__ import annotations

import os

import app


def test_a_writable_install_or_a_given_cache_directory_is_left_to_numba(tmp_path) -> None:
    assert app._numba_cache_dir(str(tmp_path), {}) is None
    assert app._numba_cache_dir("/nonexistent", {"NUMBA_CACHE_DIR": "/somewhere"}) is None


def test_a_read_only_install_caches_in_the_user_cache_or_else_the_temporary_directory(tmp_path, monkeypatch) -> None:
    install, home_cache = tmp_path / "site-packages" / "app", tmp_path / "cache"
    install.mkdir(parents=True)
    real = os.access
    read_only = {str(install), str(home_cache / "depthpilot" / "numba")}
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) in read_only else real(p, mode))
    d = app._numba_cache_dir(str(install), {"XDG_CACHE_HOME": str(home_cache)})
    assert d is not None and os.path.basename(d).startswith("depthpilot-numba-") and os.path.isdir(d)
    read_only.discard(str(home_cache / "depthpilot" / "numba"))
    assert app._numba_cache_dir(str(install), {"XDG_CACHE_HOME": str(home_cache)}) == str(home_cache / "depthpilot" / "numba")
