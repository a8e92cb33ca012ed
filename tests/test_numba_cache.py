"""The kernel cache's key and the first-run check the launcher announces compilation by."""

from __future__ import annotations

import hashlib

from sitl import numba_cache


def test_a_cache_without_this_checkouts_kernels_is_cold(tmp_path):
    src = tmp_path / "repo" / "autopilot"
    src.mkdir(parents=True)
    cache = tmp_path / "cache"
    cache.mkdir()
    assert numba_cache.is_cold(str(cache), src)
    other = cache / "autopilot_0123456789abcdef0123456789abcdef01234567"   # another checkout's
    other.mkdir()
    (other / "core.step-12.py311.nbi").write_bytes(b"\0")
    assert numba_cache.is_cold(str(cache), src)
    ours = cache / f"autopilot_{hashlib.sha1(str(src.resolve()).encode()).hexdigest()}"
    ours.mkdir()
    (ours / "notes.txt").write_text("not a kernel")
    assert numba_cache.is_cold(str(cache), src)
    (ours / "core.step-12.py311.nbi").write_bytes(b"\0")
    assert not numba_cache.is_cold(str(cache), src)


def test_the_digest_covers_subpackages(tmp_path):
    (tmp_path / "pkg" / "sub").mkdir(parents=True)
    (tmp_path / "pkg" / "a.py").write_text("x = 1\n")
    (tmp_path / "pkg" / "sub" / "b.py").write_text("y = 1\n")
    before = numba_cache.source_digest(["pkg"], root=tmp_path, recursive=True)
    (tmp_path / "pkg" / "sub" / "b.py").write_text("y = 2\n")
    assert numba_cache.source_digest(["pkg"], root=tmp_path, recursive=True) != before
