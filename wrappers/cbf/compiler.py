"""Compile C source into a shared library, cache it per user, and load only the bytes that were built.

:func:`compile_source` is the one place the CBF code (the backup rollout of
:mod:`wrappers.cbf.native`, the exact QP of :mod:`wrappers.cbf.qp_native`) turns C into something
``ctypes`` calls. Loading a library runs its code, so the cache must not let anyone else choose what
is loaded (DECISIONS.md#kernel-cache has the design and the speed without a compiler):

- **Where.** ``$SAFE_NAV_CACHE`` if set, else ``$XDG_CACHE_HOME/safe_nav/kernels`` (an absolute
  ``$XDG_CACHE_HOME`` only, as the XDG spec says), else ``~/.cache/safe_nav/kernels``. A per-user
  directory under the home directory rather than one under the world-writable temporary directory:
  there another user can create the expected name first, in the home directory they cannot, and it
  survives reboots, so the kernels are compiled once per machine and user.
- **Private.** The directory is created with mode 0700 and used only if it is a directory (not a
  symbolic link), owned by the effective uid and neither group- nor other-writable. The check is
  made on an open descriptor of the directory, and every later access in it goes through that
  descriptor (``dir_fd``), so renaming a parent after the check cannot redirect it.
- **Verified.** An entry is ``<prefix>_<key>.so`` and its record ``<prefix>_<key>.so.sha256``, the
  sha256 of the library written when it was built; ``key`` hashes the source, the compiler
  command and the machine. Before loading, the library is read through one descriptor (no
  symbolic link; a regular file owned by the user, not group- or other-writable) and hashed, and
  the digest is compared with the record. A missing record or a different digest: not loaded, a
  ``RuntimeWarning``, rebuilt over it. The bytes that were hashed are then written to a new 0700
  directory of a random name in the cache and loaded from there (on Linux through
  ``/proc/self/fd/<cache descriptor>/...``), and the copy is removed: what is loaded is what was
  hashed, and the path is unique, so the dynamic loader (which matches already loaded libraries
  by name) cannot hand back another library. Within a process the same source is verified and
  loaded once.
- **Parallel builds** (pytest-xdist, Ray workers): the compiler writes into a fresh private
  ``tempfile.mkdtemp()``; the record and then the library are written to the cache under unique
  names and renamed into place with ``os.replace``, so readers see a whole old or a whole new file,
  and a library is never visible without its record (the record goes first).
- **Cache errors** (the directory cannot be created or opened, is not private, is read-only, the
  disk is full, an entry cannot be read): a ``RuntimeWarning`` naming the path and the problem,
  then the library is built into a private ``tempfile.mkdtemp()`` and loaded from there, uncached
  (the build directory is removed once loaded); a verified entry that cannot be copied inside the
  cache (read-only) is loaded from a copy in such a directory. The kernels stay compiled, at one C
  compile per process; eager torch would be far slower per call.
- **``$CC``** is split with :func:`shlex.split`, so it may carry a launcher and flags
  (``CC="ccache gcc"``, ``CC="gcc -O2"``); ``-O3`` is added unless it has an ``-O`` flag, and
  ``-ffp-contract=off`` always (no fused multiply-add: the same bits on every CPU; without
  ``-ffast-math`` no optimisation level reorders floating-point arithmetic, so ``-O3`` and ``-O2``
  give the same bits, DECISIONS.md#kernel-optimisation-level). Without ``$CC``: ``cc``, else ``gcc``.

Without a compiler, or when the compile fails (``CC=false``), :class:`NativeUnavailableError`: the
callers fall back to eager torch or numpy. POSIX only (ownership by uid, ``cc``, ``.so``).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import os
import platform
import secrets
import shlex
import shutil
import stat
import subprocess
import tempfile
import warnings
from pathlib import Path

__all__ = ["CacheError", "NativeUnavailableError", "cache_dir", "compile_source", "user_cache_dir"]


class NativeUnavailableError(Exception):
    """The C kernel cannot be built here (no compiler, a function that cannot be traced, a failed compile)."""


class CacheError(OSError):
    """A cache directory or entry cannot be used: not creatable, not private, unreadable."""


class _UntrustedEntryError(CacheError):
    """A cache entry that is there but must not be used (not a private regular file, an oversized record)."""


_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_DIR_FLAGS = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | _NOFOLLOW | _CLOEXEC
_READ_FLAGS = os.O_RDONLY | _NOFOLLOW | _CLOEXEC | getattr(os, "O_NONBLOCK", 0)  # a planted FIFO must not block
_NEW_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC
#: Seconds one C compile may take.
_COMPILE_TIMEOUT = 120
#: The most bytes a digest record may hold (a hex sha256 and a newline).
_RECORD_MAX = 128
_UNCACHED = "compiling into a private temporary directory instead (uncached)"
#: The libraries loaded in this process, by entry name: each is verified and loaded once per process.
_LOADED: dict[str, ctypes.CDLL] = {}


def _user_cache_root() -> Path:
    """``$XDG_CACHE_HOME/safe_nav`` (absolute only), else ``~/.cache/safe_nav``.

    Raises:
        CacheError: no home directory.
    """
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if os.path.isabs(xdg):
        return Path(xdg) / "safe_nav"
    try:
        return Path.home() / ".cache" / "safe_nav"
    except (RuntimeError, KeyError) as exc:
        raise CacheError(f"no home directory for a cache ({exc}); set $SAFE_NAV_CACHE") from exc


def cache_dir() -> Path:
    """The kernel cache's path: ``$SAFE_NAV_CACHE``, else the user's cache ``.../safe_nav/kernels``.

    Not created or checked here (:func:`compile_source` does both).

    Raises:
        CacheError: no ``$SAFE_NAV_CACHE`` and no home directory.
    """
    override = os.environ.get("SAFE_NAV_CACHE", "")
    return Path(override).expanduser() if override else _user_cache_root() / "kernels"


def user_cache_dir(name: str) -> Path:
    """A private per-user directory ``<user cache>/safe_nav/<name>``, created 0700, checked as the kernel cache.

    For other tools' caches (the planners point torch inductor's at one).

    Raises:
        CacheError: no home directory, it cannot be created or opened, or it is not private.
    """
    path = _user_cache_root() / name
    os.close(_open_private_dir(path))
    return path


def _check_private(st: os.stat_result, what: str, error: type[CacheError] = CacheError) -> None:
    """Raise ``error`` unless ``st`` is owned by the effective uid and neither group- nor other-writable."""
    uid = os.geteuid()
    if st.st_uid != uid:
        raise error(f"{what} is owned by uid {st.st_uid}, not by this user (uid {uid})")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise error(f"{what} is writable by group or others (mode {stat.S_IMODE(st.st_mode):o})")


def _open_private_dir(path: Path) -> int:
    """Create ``path`` (mode 0700; missing parents by the umask) and return a descriptor of it, checked private.

    Raises:
        CacheError: it cannot be created or opened, is a symbolic link or not a directory, or is not private.
    """
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        if path.is_symlink():
            raise CacheError(f"the directory is a symbolic link (to {os.readlink(path)})")
        fd = os.open(path, _DIR_FLAGS)
    except CacheError:
        raise
    except OSError as exc:
        raise CacheError(f"cannot create or open the directory: {exc.strerror or exc}") from exc
    try:
        st = os.fstat(fd)
        if not stat.S_ISDIR(st.st_mode):
            raise CacheError("not a directory")
        _check_private(st, "the directory")
    except BaseException:
        os.close(fd)
        raise
    return fd


def _compiler() -> list[str]:
    """The compiler command: ``$CC`` split like a shell would, else ``cc``, else ``gcc``.

    Raises:
        NativeUnavailableError: ``$CC`` cannot be split, or no compiler is found.
    """
    cc = os.environ.get("CC", "").strip()
    if cc:
        try:
            argv = shlex.split(cc)
        except ValueError as exc:
            raise NativeUnavailableError(f"$CC={cc!r} cannot be split into a command: {exc}") from exc
        if argv:
            return argv
    found = shutil.which("cc") or shutil.which("gcc")
    if not found:
        raise NativeUnavailableError("no C compiler found (set $CC, or install cc/gcc)")
    return [found]


def _warn(root: Path | None, problem: object, action: str) -> None:
    where = str(root) if root is not None else "(no cache path)"
    warnings.warn(f"safe_nav kernel cache {where}: {problem}; {action}", RuntimeWarning, stacklevel=2)


def _build(source: str, command: list[str], stem: str) -> tuple[Path, bytes]:
    """Compile ``source`` into a fresh private build directory: ``(directory, library bytes)``.

    The caller removes the directory. Raises:
        NativeUnavailableError: the build directory cannot be made, or the compile failed.
    """
    try:
        build = Path(tempfile.mkdtemp(prefix="safe_nav_build_"))
    except OSError as exc:
        raise NativeUnavailableError(f"cannot create a build directory: {exc}") from exc
    try:
        src, out = build / f"{stem}.c", build / f"{stem}.so"
        src.write_text(source)
        cmd = [*command, "-o", str(out), str(src), "-lm"]
        subprocess.run(cmd, check=True, capture_output=True, timeout=_COMPILE_TIMEOUT)
        return build, out.read_bytes()
    except (OSError, subprocess.SubprocessError) as exc:
        shutil.rmtree(build, ignore_errors=True)
        detail = getattr(exc, "stderr", b"") or b""
        raise NativeUnavailableError(f"C compile failed: {exc} {detail.decode(errors='replace')[:500]}") from exc


def _read_private(dir_fd: int, name: str, limit: int | None = None) -> bytes:
    """Open ``name`` in the directory (no symbolic link), check it is a private regular file, read it.

    Raises:
        FileNotFoundError: no such entry.
        _UntrustedEntryError: it is not a private regular file, or larger than ``limit`` bytes.
        CacheError: it cannot be opened or read.
    """
    try:
        fd = os.open(name, _READ_FLAGS, dir_fd=dir_fd)
    except FileNotFoundError:
        raise
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise _UntrustedEntryError(f"{name} is a symbolic link") from exc
        raise CacheError(f"cannot open {name}: {exc.strerror or exc}") from exc
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise _UntrustedEntryError(f"{name} is not a regular file")
        _check_private(st, name, _UntrustedEntryError)
        chunks, size = [], 0
        while chunk := os.read(fd, 1 << 20):
            chunks.append(chunk)
            size += len(chunk)
            if limit is not None and size > limit:
                raise _UntrustedEntryError(f"{name} is larger than {limit} bytes")
        return b"".join(chunks)
    except _UntrustedEntryError:
        raise
    except OSError as exc:
        raise CacheError(f"cannot read {name}: {exc.strerror or exc}") from exc
    finally:
        os.close(fd)


def _cached(dir_fd: int, root: Path, stem: str) -> bytes | None:
    """The cached library's bytes if they match their record; ``None`` to build it: absent, or not trusted (warned).

    Raises:
        CacheError: an entry cannot be opened or read.
    """
    lib_name = f"{stem}.so"
    try:
        data = _read_private(dir_fd, lib_name)
    except FileNotFoundError:
        return None
    except _UntrustedEntryError as exc:
        _warn(root, f"{exc}: not loading it", "rebuilding it")
        return None
    try:
        recorded: str | None = _read_private(dir_fd, f"{lib_name}.sha256", _RECORD_MAX).decode(errors="replace").strip()
    except FileNotFoundError:
        recorded = None
    except _UntrustedEntryError as exc:
        _warn(root, f"the digest record of {lib_name}: {exc}: not loading it", "rebuilding it")
        return None
    if recorded != hashlib.sha256(data).hexdigest():
        problem = "has no digest record" if recorded is None else "does not match its recorded sha256"
        _warn(root, f"{lib_name} {problem}: not loading it", "rebuilding it")
        return None
    return data


def _write_new(dir_fd: int, name: str, data: bytes, mode: int) -> None:
    """Write ``data`` to a new file ``name`` in the directory (fails if it exists)."""
    fd = os.open(name, _NEW_FLAGS, mode, dir_fd=dir_fd)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
    finally:
        os.close(fd)


def _store(dir_fd: int, stem: str, data: bytes) -> None:
    """Write the record, then the library, each under a unique name renamed into place.

    Raises:
        OSError: a write or rename failed (nothing half-written is left under the final names).
    """
    lib_name = f"{stem}.so"
    token = f"{os.getpid()}.{secrets.token_hex(6)}"
    lib_tmp, rec_tmp = f".{lib_name}.{token}.tmp", f".{lib_name}.sha256.{token}.tmp"
    try:
        _write_new(dir_fd, rec_tmp, f"{hashlib.sha256(data).hexdigest()}\n".encode(), 0o600)
        _write_new(dir_fd, lib_tmp, data, 0o700)
        os.replace(rec_tmp, f"{lib_name}.sha256", src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
        os.replace(lib_tmp, lib_name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
    except OSError:
        for name in (lib_tmp, rec_tmp):
            with contextlib.suppress(OSError):
                os.unlink(name, dir_fd=dir_fd)
        raise


def _load_copy(dir_fd: int, root: Path, stem: str, data: bytes) -> ctypes.CDLL:
    """Load ``data`` (hashed already) from a fresh copy in a new private directory of a random name in the cache.

    On Linux the path goes through the cache's descriptor (``/proc/self/fd/N/...``), so it names
    the checked directory whatever happened to its parents; the random name also makes the path
    unique, so the dynamic loader cannot hand back an earlier library loaded under the same name.
    The copy is removed once loaded. Raises:
        OSError: the copy cannot be written or does not load.
    """
    sub, name = f".load.{os.getpid()}.{secrets.token_hex(8)}", f"{stem}.so"
    os.mkdir(sub, 0o700, dir_fd=dir_fd)
    try:
        sub_fd = os.open(sub, _DIR_FLAGS, dir_fd=dir_fd)
        try:
            _write_new(sub_fd, name, data, 0o700)
            try:
                proc = f"/proc/self/fd/{dir_fd}/{sub}/{name}"
                return ctypes.CDLL(proc if os.path.exists(proc) else str(root / sub / name))
            finally:
                with contextlib.suppress(OSError):
                    os.unlink(name, dir_fd=sub_fd)
        finally:
            os.close(sub_fd)
    finally:
        with contextlib.suppress(OSError):
            os.rmdir(sub, dir_fd=dir_fd)


def _load_built(build: Path, stem: str) -> ctypes.CDLL:
    """Load ``<stem>.so`` from the private directory ``build`` (made by :func:`tempfile.mkdtemp`).

    Raises:
        NativeUnavailableError: it does not load.
    """
    try:
        return ctypes.CDLL(str(build / f"{stem}.so"))
    except OSError as exc:
        raise NativeUnavailableError(f"the compiled library does not load: {exc}") from exc


def _load_private_copy(stem: str, data: bytes) -> ctypes.CDLL:
    """Load ``data`` (hashed already) from a copy in a new private temporary directory, then remove it.

    Raises:
        NativeUnavailableError: the copy cannot be written or does not load.
    """
    try:
        build = Path(tempfile.mkdtemp(prefix="safe_nav_load_"))
    except OSError as exc:
        raise NativeUnavailableError(f"cannot create a private temporary directory: {exc}") from exc
    try:
        (build / f"{stem}.so").write_bytes(data)
        return _load_built(build, stem)
    except OSError as exc:
        raise NativeUnavailableError(f"cannot write a private copy of {stem}.so: {exc}") from exc
    finally:
        shutil.rmtree(build, ignore_errors=True)


def _uncached(source: str, command: list[str], stem: str) -> ctypes.CDLL:
    """Build into a private temporary directory, load from there, remove it.

    Raises:
        NativeUnavailableError: the build or the load failed.
    """
    build, _ = _build(source, command, stem)
    try:
        return _load_built(build, stem)
    finally:
        shutil.rmtree(build, ignore_errors=True)


def _through_cache(dir_fd: int, root: Path, source: str, command: list[str], stem: str) -> ctypes.CDLL:
    """The verified cached library, else a new build stored in the cache; loaded from a temporary copy on errors.

    Raises:
        CacheError: an entry cannot be opened or read.
        NativeUnavailableError: the build failed, or the library does not load from a temporary copy either.
    """
    data = _cached(dir_fd, root, stem)
    if data is None:
        build, data = _build(source, command, stem)
        try:
            _store(dir_fd, stem, data)
        except OSError as exc:
            _warn(root, f"cannot store {stem}.so ({exc.strerror or exc})", "loading it uncached")
            return _load_built(build, stem)
        finally:
            shutil.rmtree(build, ignore_errors=True)
    try:
        return _load_copy(dir_fd, root, stem, data)
    except OSError as exc:  # e.g. a read-only cache: the verified bytes are as good in a private temporary copy
        _warn(root, f"cannot load a copy of {stem}.so there ({exc.strerror or exc})", "loading a temporary copy")
        return _load_private_copy(stem, data)


def compile_source(source: str, prefix: str = "backup") -> ctypes.CDLL:
    """Compile C ``source`` into a shared library ``<prefix>_<key>.so``, cached per user and verified; load it.

    The cache and its checks are the module docstring's: a cached library is loaded only if its
    sha256 matches the record written when it was built; any cache problem is a
    ``RuntimeWarning`` and an uncached build, never an exception of its own. The same source
    (and compiler) again in the same process returns the library loaded the first time.

    Raises:
        NativeUnavailableError: no compiler, the compile failed (e.g. ``CC=false``), no private
            temporary build directory, or the built library does not load.
    """
    compiler = _compiler()
    level = () if any(a.startswith("-O") for a in compiler[1:]) else ("-O3",)
    # No fused multiply-add contraction: the same source gives the same bits on every CPU (GCC contracts by
    # default where the target has FMA, e.g. aarch64), so records do not depend on the machine.
    command = [*compiler, *level, "-ffp-contract=off", "-shared", "-fPIC"]
    key = hashlib.sha256("\0".join([source, *command, platform.system(), platform.machine()]).encode())
    stem = f"{prefix}_{key.hexdigest()[:20]}"
    if stem in _LOADED:
        return _LOADED[stem]
    root: Path | None = None
    try:
        root = cache_dir()
        dir_fd = _open_private_dir(root)
    except CacheError as exc:
        _warn(root, exc, _UNCACHED)
        lib = _uncached(source, command, stem)
    else:
        try:
            lib = _through_cache(dir_fd, root, source, command, stem)
        except CacheError as exc:
            _warn(root, exc, _UNCACHED)
            lib = _uncached(source, command, stem)
        finally:
            os.close(dir_fd)
    _LOADED[stem] = lib
    return lib
