"""The kernel cache's key and the first-run check the launcher announces compilation by."""

from __future__ import annotations

from sitl import numba_cache


def test_a_cache_without_compiled_kernels_is_cold_and_one_with_an_index_is_not(tmp_path):
    assert numba_cache.is_cold(str(tmp_path))
    (tmp_path / "autopilot_x").mkdir()
    (tmp_path / "autopilot_x" / "note.txt").write_text("not a kernel")
    assert numba_cache.is_cold(str(tmp_path))
    (tmp_path / "autopilot_x" / "core.step-12.py311.nbi").write_bytes(b"\0")
    assert not numba_cache.is_cold(str(tmp_path))


def test_the_digest_covers_subpackages(tmp_path):
    (tmp_path / "pkg" / "sub").mkdir(parents=True)
    (tmp_path / "pkg" / "a.py").write_text("x = 1\n")
    (tmp_path / "pkg" / "sub" / "b.py").write_text("y = 1\n")
    before = numba_cache.source_digest(["pkg"], root=tmp_path, recursive=True)
    (tmp_path / "pkg" / "sub" / "b.py").write_text("y = 2\n")
    assert numba_cache.source_digest(["pkg"], root=tmp_path, recursive=True) != before
