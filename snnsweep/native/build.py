"""Building, caching and loading the native library: only from a folder no one else can write, only
a file whose hash matches the one recorded when it was built, and one compiler run per machine.

A library that anyone could plant runs its constructor inside the next training, and a damaged
one (truncated, zero bytes, overwritten) kills the process with SIGBUS or SIGILL at its first
call. So the cache folder is the per-user `$XDG_CACHE_HOME/snnsweep/native`
(`~/.cache/snnsweep/native`; one build per user and machine, whatever folder a sweep stores into):
created 0700, refused when it or a file in it belongs to another user or is group/other-writable
(then `<compile cache>/native`, `snnsweep.agents.compiling.CACHE_ENV`, where that is set and
private, with a notice; never the shared temp dir). Each build writes
`<name>-<key>.so` and its sha256 in `<name>-<key>.so.sha256`; a load reads the file through one
descriptor, checks its owner, mode and hash there, and hands the same descriptor to the dynamic
loader (`/proc/self/fd/N`), so what was checked is what runs. A mismatch is rebuilt (one notice).

Builds are hand-written rather than `torch.utils.cpp_extension` (see docs/ARCHITECTURE.md): plain
`g++` on the C++ sources, keyed by their bytes, the compiler, its flags and the CPU; compiled
beside the target and renamed into place, under an exclusive `fcntl.flock` on `<name>-<key>.lock`
so that the Ray workers of a fresh machine compile once and the rest wait and load.
"""
from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import shutil
import stat
import subprocess
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from snnsweep.agents.compiling import CACHE_ENV, notice

HERE = Path(__file__).resolve().parent
# the training library: the spiking DQN kernels and the CartPole step, one build, one notice where it cannot build
SOURCES = (HERE / "spiking_td.cpp", HERE / "cartpole_step.cpp")
NAME = "spiking_td"
FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-shared", "-fPIC", "-std=c++17")
HASH_SUFFIX = ".sha256"


class NativeUnavailable(RuntimeError):
    """The library cannot be built or loaded here (no compiler, a failed build, no private cache
    folder, a library without the entry points): use the torch path."""


_built_here = False  # whether this process compiled a library (rather than loading a cached build)


def built_now() -> bool:
    return _built_here


def _cpu_key() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def _compiler() -> str:
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        raise NativeUnavailable("no C++ compiler found")
    return compiler


def library_key(sources: Sequence[Path], compiler: str) -> str:
    """What a build depends on: the sources' bytes, the compiler and its flags, the CPU."""
    source = b"\0".join(Path(p).read_bytes() for p in sources)
    return hashlib.sha256(source + " ".join((compiler, *FLAGS, _cpu_key())).encode()).hexdigest()[:16]


def unsafe_reason(st: os.stat_result, what: str) -> str | None:
    """Why a folder or file with this status must not be trusted (None: it may)."""
    if st.st_uid != os.geteuid():
        return f"{what} belongs to another user (uid {st.st_uid})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"{what} is writable by other users (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _private_folder(path: Path) -> str | None:
    """Create `path` (0700; missing parents with the default mode) unless it exists, and say why it
    cannot hold the library (None: it can)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            path.mkdir(mode=0o700)
        except FileExistsError:
            pass
        st = path.stat()  # a symbolic link is judged by the folder it names
    except OSError as exc:
        return f"{path} cannot be created ({exc.strerror or exc})"
    if not stat.S_ISDIR(st.st_mode):
        return f"{path} is not a folder"
    return unsafe_reason(st, str(path))


def user_cache_folder() -> Path:
    """The per-user cache: $XDG_CACHE_HOME/snnsweep/native, else ~/.cache/snnsweep/native."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "snnsweep" / "native"


_refusals_told: set[str] = set()


def cache_folder() -> Path:
    """The folder the library is built in and loaded from: the per-user folder, one build per user and
    machine whatever folder a sweep stores into; where it cannot be private, `<compile cache>/native`
    (with one notice), if the compile cache is set and that folder is private. Raises NativeUnavailable
    where neither is."""
    folder = user_cache_folder()
    refused = _private_folder(folder)
    if refused is None:
        return folder
    reason = None
    if os.environ.get(CACHE_ENV):
        fallback = Path(os.environ[CACHE_ENV]) / "native"
        reason = _private_folder(fallback)
        if reason is None:
            if refused not in _refusals_told:
                _refusals_told.add(refused)
                notice(f"not using {folder} for the native library ({refused}); using {fallback}")
            return fallback
    raise NativeUnavailable(f"no private folder for the native library: {refused}{'; ' + reason if reason else ''}")


def _read_checked(path: Path) -> tuple[int, bytes]:
    """(descriptor, bytes) of a regular file this user owns and no one else can write, read through the
    one descriptor (the caller closes it); raises OSError (missing) or ValueError (unsafe)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except FileNotFoundError:
        raise
    except OSError as exc:  # a symbolic link (O_NOFOLLOW), no permission
        raise ValueError(f"{path} cannot be read ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{path} is not a regular file")
        reason = unsafe_reason(st, str(path))
        if reason:
            raise ValueError(reason)
        chunks = []
        while chunk := os.read(fd, 1 << 20):
            chunks.append(chunk)
        return fd, b"".join(chunks)
    except BaseException:
        os.close(fd)
        raise


_loaded: dict[tuple[str, str], ctypes.CDLL] = {}  # (file, sha256) -> the library loaded from it in this process


def _load_verified(target: Path) -> ctypes.CDLL | None:
    """The library at `target` if it matches its recorded hash (None: missing, or no record yet);
    raises ValueError where it is damaged or unsafe."""
    record = target.with_name(target.name + HASH_SUFFIX)
    try:
        fd, data = _read_checked(target)
    except FileNotFoundError:
        return None
    try:
        try:
            record_fd, expected = _read_checked(record)
            os.close(record_fd)
        except FileNotFoundError:
            return None  # built before hashes were recorded, or a build that stopped between its renames
        digest = hashlib.sha256(data).hexdigest()
        if digest != expected.decode(errors="replace").strip():
            raise ValueError(f"{target} does not match its recorded sha256 ({len(data)} bytes)")
        if (str(target), digest) in _loaded:
            return _loaded[str(target), digest]
        # the loader opens the descriptor that was checked, not the path again
        via = f"/proc/self/fd/{fd}" if os.path.isdir("/proc/self/fd") else str(target)
        try:
            lib = ctypes.CDLL(via)
        except OSError as exc:
            raise ValueError(f"{target} matches its hash but cannot be loaded: {exc}") from None
        lib._name = str(target)  # ctypes' name for it, in messages: the file, not the descriptor
        _loaded[str(target), digest] = lib
        # the descriptor stays open: the loader knows the library by the name /proc/self/fd/N, and were N
        # closed and reused, a later load of another library through it would be handed this one
        fd = -1
        return lib
    finally:
        if fd >= 0:
            os.close(fd)


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock on `path` (created 0600), held while the block runs: one builder per library."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _write_atomic(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _compile(compiler: str, sources: Sequence[Path], target: Path) -> None:
    """Compile beside `target`, record the hash, rename both into place (a reader never sees half a file)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        try:
            done = subprocess.run([compiler, *FLAGS, "-o", tmp, *map(str, sources)], capture_output=True, text=True)
        except OSError as exc:  # the compiler named is not there or cannot run
            raise NativeUnavailable(f"the C++ compiler {compiler} cannot run: {exc.strerror or exc}") from None
        if done.returncode != 0:
            first = (done.stderr.strip().splitlines() or ["(no message)"])[0]
            raise NativeUnavailable(f"building the native library failed: {first[:200]}")
        os.chmod(tmp, 0o700)
        digest = hashlib.sha256(Path(tmp).read_bytes()).hexdigest()
        # the record first: a reader that finds the new library finds its hash (one that finds the
        # new record beside an older library sees a mismatch and waits for this lock)
        _write_atomic(target.with_name(target.name + HASH_SUFFIX), f"{digest}\n".encode())
        os.replace(tmp, target)
        global _built_here
        _built_here = True
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load(sources: Sequence[Path] = SOURCES, name: str = NAME) -> ctypes.CDLL:
    """The library built from `sources` (their symbols in one shared object), from the cache where a
    verified build is there, else compiled once (under the lock; others wait and load it). Raises
    NativeUnavailable where it cannot be built or loaded. Benchmarks build other revisions with
    their own `sources` and `name`."""
    compiler = _compiler()
    folder = cache_folder()
    target = folder / f"{name}-{library_key(sources, compiler)}.so"
    try:
        lib = _load_verified(target)
    except ValueError:
        lib = None  # damaged or unsafe: decided again under the lock, where no build is half done
    if lib is not None:
        return lib
    with _locked(target.with_suffix(".lock")):
        try:
            lib = _load_verified(target)  # another process built it while this one waited
        except ValueError as exc:
            notice(f"the cached native library cannot be used ({exc}); rebuilding it")
            lib = None
        if lib is None:
            _compile(compiler, sources, target)
            try:
                lib = _load_verified(target)
            except ValueError as exc:
                raise NativeUnavailable(str(exc)) from None
        if lib is None:
            raise NativeUnavailable(f"{target} vanished right after it was built")
        return lib
