"""The kernel cache: planted libraries are not loaded, cache errors warn and fall back, ``$CC``, no compiler."""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from wrappers import BackupConditions, SafetyFilter, SafetyFilterConfig
from wrappers.cbf import compiler, qp_native
from wrappers.cbf.compiler import NativeUnavailableError, compile_source

torch.set_num_threads(1)

#: The kernel the tests build: ``value()`` returns 1; a planted library returns :data:`_PLANTED`.
_SOURCE = "int value(void) { return 1; }\n"
_PLANTED = 2
_OTHER_UID = 12345


def _planted_bytes(tmp_path: Path) -> bytes:
    """A shared library whose ``value()`` returns :data:`_PLANTED` (what an attacker would put in the cache)."""
    src, out = tmp_path / "planted.c", tmp_path / "planted.so"
    src.write_text(f"int value(void) {{ return {_PLANTED}; }}\n")
    subprocess.run(["cc", "-shared", "-fPIC", "-o", str(out), str(src)], check=True, capture_output=True)
    return out.read_bytes()


def _replace(path: Path, data: bytes) -> None:
    """Put ``data`` at ``path`` as a new file (never rewrite a loaded library in place)."""
    tmp = path.with_name(path.name + ".planting")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _entry(cache: Path) -> Path:
    (lib,) = cache.glob("*.so")
    return lib


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(autouse=True)
def _fresh(monkeypatch: pytest.MonkeyPatch) -> None:
    """No library loaded by an earlier test is handed back, and ``$CC`` is the default one."""
    monkeypatch.setattr(compiler, "_LOADED", {})
    monkeypatch.delenv("CC", raising=False)


@pytest.fixture()
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    path = tmp_path / "cache"
    monkeypatch.setenv("SAFE_NAV_CACHE", str(path))
    return path


@pytest.fixture()
def stem_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """The entry name :data:`_SOURCE` gets (learnt from a build in a cache of its own, as an attacker could)."""
    scratch = tmp_path / "scratch"
    with monkeypatch.context() as m:
        m.setenv("SAFE_NAV_CACHE", str(scratch))
        assert compile_source(_SOURCE, "t").value() == 1
    compiler._LOADED.clear()
    return _entry(scratch).name


def test_a_build_is_cached_with_its_digest_in_a_private_directory_and_reloaded(cache: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert compile_source(_SOURCE, "t").value() == 1
        lib = _entry(cache)
        assert (cache.stat().st_mode & 0o777) == 0o700
        assert Path(f"{lib}.sha256").read_text().strip() == _digest(lib.read_bytes())
        assert sorted(p.name for p in cache.iterdir()) == [lib.name, f"{lib.name}.sha256"]  # no leftovers
        compiler._LOADED.clear()
        mtime = lib.stat().st_mtime_ns
        assert compile_source(_SOURCE, "t").value() == 1
        assert lib.stat().st_mtime_ns == mtime  # loaded from the cache, not rebuilt


def test_a_planted_library_with_a_wrong_digest_is_not_loaded(cache: Path, tmp_path: Path) -> None:
    assert compile_source(_SOURCE, "t").value() == 1
    lib = _entry(cache)
    _replace(lib, _planted_bytes(tmp_path))  # the record still holds the real library's digest
    compiler._LOADED.clear()
    with pytest.warns(RuntimeWarning, match="does not match its recorded sha256: not loading it"):
        assert compile_source(_SOURCE, "t").value() == 1
    assert Path(f"{lib}.sha256").read_text().strip() == _digest(lib.read_bytes())  # rebuilt over it


def test_a_planted_library_without_a_record_is_not_loaded(cache: Path, tmp_path: Path, stem_name: str) -> None:
    cache.mkdir(mode=0o700)
    _replace(cache / stem_name, _planted_bytes(tmp_path))
    with pytest.warns(RuntimeWarning, match="has no digest record: not loading it"):
        assert compile_source(_SOURCE, "t").value() == 1


@pytest.mark.parametrize("kind", ["other-uid", "world-writable", "symlink"])
def test_a_planted_cache_directory_is_not_used(
    kind: str, tmp_path: Path, stem_name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Another user's directory under the expected name, with a planted library *and* a matching record."""
    if kind != "world-writable" and os.geteuid() != 0:
        pytest.skip("needs root to chown to another uid")
    planted = _planted_bytes(tmp_path)
    attacker = tmp_path / "attacker"
    attacker.mkdir()
    (attacker / stem_name).write_bytes(planted)
    (attacker / f"{stem_name}.sha256").write_text(_digest(planted) + "\n")
    if kind == "world-writable":
        attacker.chmod(0o777)
    else:
        for path in (attacker, *attacker.iterdir()):
            os.chown(path, _OTHER_UID, _OTHER_UID)
    cache = attacker
    if kind == "symlink":
        cache = tmp_path / "link"
        cache.symlink_to(attacker)
    monkeypatch.setenv("SAFE_NAV_CACHE", str(cache))
    problem = {"other-uid": f"owned by uid {_OTHER_UID}", "world-writable": "writable by group or others"}
    with pytest.warns(RuntimeWarning, match=problem.get(kind, "symbolic link")) as record:
        assert compile_source(_SOURCE, "t").value() == 1
    assert str(cache) in str(record[0].message) and "uncached" in str(record[0].message)
    assert sorted(p.name for p in attacker.iterdir()) == sorted([stem_name, f"{stem_name}.sha256"])  # untouched


def test_an_unwritable_cache_falls_back_with_a_warning(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A cache path under a regular file: cannot be created, even by root."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    cache = blocker / "cache"
    monkeypatch.setenv("SAFE_NAV_CACHE", str(cache))
    with pytest.warns(RuntimeWarning, match="cannot create or open the directory") as record:
        assert compile_source(_SOURCE, "t").value() == 1
    assert str(cache) in str(record[0].message)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_a_full_disk_falls_back_with_a_warning_and_leaves_nothing(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full(*_: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(compiler, "_write_new", full)
    with pytest.warns(RuntimeWarning, match="cannot store .*No space left on device"):
        assert compile_source(_SOURCE, "t").value() == 1
    assert list(cache.iterdir()) == []


def test_a_cache_that_cannot_hold_the_load_copy_loads_a_temporary_copy(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A valid entry in a cache that has become read-only: its verified bytes are loaded from a private copy."""
    assert compile_source(_SOURCE, "t").value() == 1
    compiler._LOADED.clear()

    def read_only(*_: object) -> None:
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(compiler, "_load_copy", read_only)
    with pytest.warns(RuntimeWarning, match="Read-only file system.*temporary copy"):
        assert compile_source(_SOURCE, "t").value() == 1


def test_no_cache_and_no_temporary_directory_raise_native_unavailable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("SAFE_NAV_CACHE", str(blocker / "cache"))
    monkeypatch.setattr(tempfile, "tempdir", str(blocker / "tmp"))
    with pytest.warns(RuntimeWarning), pytest.raises(NativeUnavailableError, match="build directory"):
        compile_source(_SOURCE, "t")


_PARALLEL_BUILD = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("compiler", sys.argv[1])
compiler = importlib.util.module_from_spec(spec)
spec.loader.exec_module(compiler)
assert compiler.compile_source(sys.argv[2], "t").value() == 1
"""


def test_parallel_cold_builds_agree_without_warnings(cache: Path) -> None:
    """Several processes build the same kernel into an empty cache at once: all load it, none warns."""
    cmd = [sys.executable, "-W", "error", "-c", _PARALLEL_BUILD, compiler.__file__, _SOURCE]
    procs = [subprocess.Popen(cmd, stderr=subprocess.PIPE) for _ in range(4)]
    errors = [p.communicate(timeout=120)[1].decode() for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, errors
    lib = _entry(cache)
    assert sorted(p.name for p in cache.iterdir()) == [lib.name, f"{lib.name}.sha256"]
    assert Path(f"{lib}.sha256").read_text().strip() == _digest(lib.read_bytes())


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
@pytest.mark.parametrize("cc", ["gcc -DVALUE=3", "env gcc -O3 -DVALUE=3", 'gcc "-DVALUE=3"'])
def test_cc_may_carry_a_launcher_and_flags(cc: str, cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CC", cc)
    assert compile_source("int value(void) { return VALUE; }\n", "t").value() == 3


def test_cc_false_or_unsplittable_raises_native_unavailable(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CC", "false")
    with pytest.raises(NativeUnavailableError, match="C compile failed"):
        compile_source(_SOURCE, "t")
    monkeypatch.setenv("CC", 'gcc "-DVALUE=3')
    with pytest.raises(NativeUnavailableError, match="cannot be split"):
        compile_source(_SOURCE, "t")
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.raises(NativeUnavailableError, match="C compile failed"):
        compile_source(_SOURCE, "t")


@pytest.fixture()
def _fresh_qp() -> Iterator[None]:
    qp_native._library.cache_clear()
    yield
    qp_native._library.cache_clear()


def _filters(task: UnicycleTask | QuadrotorRoomTask) -> SafetyFilter:
    bs = task.make_backup_spec()
    lo, hi = task.u_low.numpy(), task.u_high.numpy()
    cond = BackupConditions(task.f, task.g, bs, task.nx, task.nu, lo, hi)
    return SafetyFilter(task.f, task.g, [], lo, hi, SafetyFilterConfig(), conditions=cond)


@pytest.mark.usefixtures("_fresh_qp")
@pytest.mark.parametrize("task", [UnicycleTask(), QuadrotorRoomTask()], ids=["unicycle", "quadrotor"])
def test_without_a_compiler_the_filter_runs_eagerly_and_agrees(
    task: UnicycleTask | QuadrotorRoomTask, cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(0)
    xs = [task.sample_initial_state(rng) for _ in range(6)]
    us = [rng.uniform(task.u_low.numpy(), task.u_high.numpy()) for _ in xs]
    compiled = _filters(task)
    assert compiled.backend == "compiled" and qp_native._library() is not None
    expected = [compiled.filter(x, u) for x, u in zip(xs, us, strict=True)]
    monkeypatch.setenv("CC", "false")
    qp_native._library.cache_clear()
    with pytest.warns(RuntimeWarning, match="eager torch autograd.*C compile failed"):
        eager = _filters(task)
    assert eager.backend == "torch" and qp_native._library() is None
    for x, u, (u_ref, res_ref) in zip(xs, us, expected, strict=True):
        u_got, res = eager.filter(x, u)
        np.testing.assert_allclose(u_got, u_ref, rtol=1e-8, atol=1e-8)
        assert (res.status, res.fallback, res.infeasible) == (res_ref.status, res_ref.fallback, res_ref.infeasible)
