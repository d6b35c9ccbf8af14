"""The native library's cache: nothing planted in a shared folder is ever loaded, a folder or file
another user owns or can write is refused, a damaged build is rebuilt (or the torch path taken)
with one notice line instead of a crash, a library without the entry points falls back, and
processes that build at once compile once. Every load runs in a subprocess: a library that was
loaded by mistake would run its constructor there, not in the test process."""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from snnsweep.agents.compiling import CACHE_ENV
from snnsweep.native import build

GXX = shutil.which("g++") or shutil.which("c++")
pytestmark = pytest.mark.skipif(GXX is None, reason="no C++ compiler")

# a constructor that leaves a marker file: proof that a library was loaded, whichever symbols it has
PLANTED = textwrap.dedent("""
    #include <cstdio>
    __attribute__((constructor)) static void planted() {
      if (FILE* f = std::fopen(MARKER, "w")) { std::fputs("loaded", f); std::fclose(f); }
    }
""")
PROBE = 'extern "C" int probe() { return 42; }\n'


def compile_so(tmp: Path, source: str, name: str, *defines: str) -> Path:
    src, out = tmp / f"{name}.cpp", tmp / f"{name}.so"
    src.write_text(source)
    subprocess.run([GXX, "-shared", "-fPIC", *defines, "-o", str(out), str(src)], check=True)
    return out


def plant(folder: Path, library: Path, name: str, mode: int = 0o777) -> Path:
    """`library` at `folder/name` with a correct hash record beside it (an attacker knows the hash of
    their own file), the folder left with `mode`."""
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / name
    shutil.copy(library, target)
    Path(f"{target}{build.HASH_SUFFIX}").write_text(hashlib.sha256(target.read_bytes()).hexdigest() + "\n")
    folder.chmod(mode)
    return target


def python(script: str, env: dict[str, str], timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True,
                          timeout=timeout, env=env)


def clean_env(tmp: Path, **extra: str) -> dict[str, str]:
    """No compile cache set, the shared temp dir and the per-user cache inside `tmp`."""
    env = {k: v for k, v in os.environ.items() if k not in (CACHE_ENV, "CXX")}
    (tmp / "shared").mkdir(exist_ok=True)
    return {**env, "TMPDIR": str(tmp / "shared"), "XDG_CACHE_HOME": str(tmp / "xdg"), **extra}


def notices(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.startswith("notice:")]


def kernel_name(compiler: str) -> str:
    return f"{build.NAME}-{build.library_key(build.SOURCES, compiler)}.so"


TRAIN = """
    from snnsweep.agents.dqn import DQNMember, DQNSettings, train_population
    from snnsweep.snn import Membrane
    results = train_population(DQNSettings(episodes=2), [DQNMember(Membrane(0.5, 0.5, 0.2), 0)])
    print("RESULT", [(r.status, r.extra["update"]) for r in results])
"""
UNAVAILABLE = "from snnsweep.agents import native_update as n; print('REASON', n.unavailable_reason())"


def test_a_library_planted_in_the_shared_temp_folder_is_never_loaded(tmp_path):
    """Whether or not a compile cache is set (inductor's default is its folder in the temp dir, which anyone
    could have created first), a library under the guessable name is not loaded: the per-user folder is
    used, and where it cannot be, a compile cache that anyone can write is refused too."""
    marker = tmp_path / "marker"
    planted = compile_so(tmp_path, PLANTED, "planted", f'-DMARKER="{marker}"')
    compiler = "/nonexistent/c++"  # nothing is built: only what is already there could be loaded
    shared = tmp_path / "shared"
    user = os.environ.get("USER") or "root"
    plant(shared / "snnsweep-native" / "native", planted, kernel_name(compiler))
    inductor = shared / f"torchinductor_{user}"
    plant(inductor / "native", planted, kernel_name(compiler))
    for env in (clean_env(tmp_path, CXX=compiler), clean_env(tmp_path, CXX=compiler, **{CACHE_ENV: str(inductor)})):
        proc = python(UNAVAILABLE, env)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert not marker.exists(), "the planted library was loaded"
        assert "REASON the C++ compiler /nonexistent/c++ cannot run" in proc.stdout, proc.stdout + proc.stderr
        assert notices(proc) == []
    (tmp_path / "xdg-file").write_text("")  # no per-user folder: the inductor folder (writable by anyone) is refused
    proc = python(UNAVAILABLE, clean_env(tmp_path, CXX=compiler, XDG_CACHE_HOME=str(tmp_path / "xdg-file"),
                                         **{CACHE_ENV: str(inductor)}))
    assert proc.returncode == 0 and not marker.exists(), proc.stderr[-2000:]
    assert (f"REASON no private folder for the native library: {tmp_path / 'xdg-file' / 'snnsweep' / 'native'} "
            "cannot be created") in proc.stdout, proc.stdout
    assert f"{inductor / 'native'} is writable by other users (mode 777)" in proc.stdout


def probe_source(tmp: Path) -> Path:
    source = tmp / "probe.cpp"
    source.write_text(PROBE)
    return source


def probe_script(source: Path) -> str:
    """Load the probe library built from `source` (building it where no verified build is cached)."""
    return f"""
        import time
        from pathlib import Path
        from snnsweep.native import build
        print("START", time.time())
        lib = build.load([Path({str(source)!r})], name="probe")
        print("PROBE", lib.probe(), "BUILT", build.built_now())
    """


def probe_output(proc: subprocess.CompletedProcess) -> str:
    return next((line for line in proc.stdout.splitlines() if line.startswith("PROBE")), "")


def user_folder(tmp: Path) -> Path:
    """The per-user cache folder of clean_env(tmp)."""
    return tmp / "xdg" / "snnsweep" / "native"


def probe_target(folder: Path, source: Path) -> Path:
    return folder / f"probe-{build.library_key([source], GXX)}.so"


@pytest.mark.parametrize("mode,owner,refused", [
    (0o775, None, "is writable by other users (mode 775)"),
    (0o707, None, "is writable by other users (mode 707)"),
    (0o700, 65534, "belongs to another user (uid 65534)"),
])
def test_a_cache_folder_another_user_owns_or_can_write_is_refused(tmp_path, mode, owner, refused):
    """A per-user folder another user owns or can write is not used: the build goes to the compile cache."""
    if owner is not None and os.geteuid() != 0:
        pytest.skip("giving a folder to another user needs root")
    marker = tmp_path / "marker"
    source = probe_source(tmp_path)
    target = probe_target(user_folder(tmp_path), source)
    plant(target.parent, compile_so(tmp_path, PLANTED + PROBE, "planted", f'-DMARKER="{marker}"'), target.name, mode)
    if owner is not None:
        os.chown(target.parent, owner, owner)
    cache = tmp_path / "cache"
    proc = python(probe_script(source), clean_env(tmp_path, CXX=GXX, **{CACHE_ENV: str(cache)}))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not marker.exists()
    assert probe_output(proc) == "PROBE 42 BUILT True"  # built afresh under the compile cache
    assert list((cache / "native").glob("probe-*.so"))
    assert notices(proc) == [f"notice: not using {target.parent} for the native library ({target.parent} {refused}); "
                             f"using {cache / 'native'}"]
    assert (cache / "native").stat().st_mode & 0o777 == 0o700


def test_a_library_file_another_user_owns_is_rebuilt_not_loaded(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("giving a file to another user needs root")
    marker = tmp_path / "marker"
    source = probe_source(tmp_path)
    target = probe_target(user_folder(tmp_path), source)
    plant(target.parent, compile_so(tmp_path, PLANTED + PROBE, "planted", f'-DMARKER="{marker}"'), target.name, 0o700)
    os.chown(target, 65534, 65534)
    proc = python(probe_script(source), clean_env(tmp_path, CXX=GXX))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not marker.exists() and probe_output(proc) == "PROBE 42 BUILT True"
    assert notices(proc) == [f"notice: the cached native library cannot be used ({target} belongs to another user "
                             f"(uid 65534)); rebuilding it"]
    assert target.stat().st_uid == os.geteuid()


def test_no_private_folder_anywhere_trains_on_the_torch_path_after_one_notice(tmp_path):
    shared = tmp_path / "open"
    (shared / "native").mkdir(parents=True)
    (shared / "native").chmod(0o777)
    (tmp_path / "xdg-file").write_text("")  # the per-user cache's parent is a file: it cannot be created
    env = clean_env(tmp_path, **{CACHE_ENV: str(shared), "XDG_CACHE_HOME": str(tmp_path / "xdg-file")})
    proc = python(TRAIN, env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "RESULT [('completed', 'torch')]" in proc.stdout
    [line] = notices(proc)
    assert line.startswith("notice: the native kernels cannot run here (no private folder for the native library: ")
    assert "is writable by other users (mode 777)" in line and "xdg-file/snnsweep" in line
    assert line.endswith("the update, action selection and environment step run on the torch path")


@pytest.mark.parametrize("damage", ["truncated", "zero-byte", "garbage", "no-hash-record"])
def test_a_damaged_cached_library_is_rebuilt_with_one_notice(tmp_path, damage):
    env = clean_env(tmp_path, CXX=GXX)
    source = probe_source(tmp_path)
    first = python(probe_script(source), env)
    assert probe_output(first) == "PROBE 42 BUILT True", first.stderr[-2000:]
    target = probe_target(user_folder(tmp_path), source)
    data = target.read_bytes()
    broken = {"truncated": data[: len(data) // 2], "zero-byte": b"", "garbage": b"\x7fELF" + os.urandom(len(data) - 4),
              "no-hash-record": data}[damage]
    target.write_bytes(broken)
    if damage == "no-hash-record":  # a build from before hashes were recorded: rebuilt without a word
        Path(f"{target}{build.HASH_SUFFIX}").unlink()
    proc = python(probe_script(source), env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert probe_output(proc) == "PROBE 42 BUILT True"
    if damage == "no-hash-record":
        assert notices(proc) == []
    else:
        assert notices(proc) == [f"notice: the cached native library cannot be used ({target} does not match its "
                                 f"recorded sha256 ({len(broken)} bytes)); rebuilding it"]
    assert target.read_bytes() == data  # the same build again
    assert probe_output(python(probe_script(source), env)) == "PROBE 42 BUILT False"  # and now it loads


def test_a_library_without_the_entry_points_trains_on_the_torch_path_after_one_notice(tmp_path):
    """A verified build of other sources under the kernel's name: the symbols are checked, not assumed."""
    stub = compile_so(tmp_path, PROBE, "stub")
    target = plant(user_folder(tmp_path), stub, kernel_name(GXX), 0o700)
    proc = python(TRAIN, clean_env(tmp_path, CXX=GXX))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "RESULT [('completed', 'torch')]" in proc.stdout
    assert notices(proc) == [f"notice: the native kernels cannot run here (the native library {target} has no "
                             "entry point snn_td_update); the update, action selection and environment step run on "
                             "the torch path"]
    assert target.read_bytes() == stub.read_bytes()


def test_processes_that_build_at_once_compile_once(tmp_path):
    """Two fresh workers start together: one compiles, the other waits for the lock and loads the
    result (the compiler is slow enough that both start before the compilation ends)."""
    log = tmp_path / "compiles"
    slow = tmp_path / "slow-c++"
    slow.write_text(f'#!/bin/sh\necho "start $(date +%s.%N)" >> {log}\nsleep 2\n{GXX} "$@" || exit 1\n'
                    f'echo "end $(date +%s.%N)" >> {log}\n')
    slow.chmod(0o755)
    env = clean_env(tmp_path, CXX=str(slow))
    script = textwrap.dedent(probe_script(probe_source(tmp_path)))
    procs = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert sorted(line for out, _ in outs for line in out.splitlines() if line.startswith("PROBE")) == [
        "PROBE 42 BUILT False", "PROBE 42 BUILT True"]
    events = [line.split() for line in log.read_text().splitlines()]
    assert [kind for kind, _ in events] == ["start", "end"]  # one compilation
    starts = [float(line.split()[1]) for out, _ in outs for line in out.splitlines() if line.startswith("START")]
    assert max(starts) < float(events[1][1])  # both were loading while it compiled


@pytest.mark.slow
def test_a_truncated_kernel_library_is_rebuilt_and_training_stays_native(tmp_path):
    """The damage that gave SIGBUS at the first update: one notice, a rebuild, native training."""
    env = clean_env(tmp_path, CXX=GXX)
    first = python(TRAIN, env)
    assert "RESULT [('completed', 'native')]" in first.stdout, first.stderr[-2000:]
    target = user_folder(tmp_path) / kernel_name(GXX)
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    proc = python(TRAIN, env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "RESULT [('completed', 'native')]" in proc.stdout
    assert notices(proc) == [f"notice: the cached native library cannot be used ({target} does not match its "
                             f"recorded sha256 ({len(data) // 2} bytes)); rebuilding it"]
    assert target.read_bytes() == data


def test_two_libraries_loaded_one_after_the_other_are_each_their_own(tmp_path):
    """The loader knows a library by the descriptor path it was opened through (/proc/self/fd/N): a second
    library opened through a reused N must not be handed the first (a benchmark builds other revisions)."""
    first, second = tmp_path / "first.cpp", tmp_path / "second.cpp"
    first.write_text('extern "C" int which() { return 1; }\n')
    second.write_text('extern "C" int which() { return 2; }\nextern "C" int only_second() { return 3; }\n')
    script = f"""
        from pathlib import Path
        from snnsweep.native import build
        a = build.load([Path({str(first)!r})], name="first")
        b = build.load([Path({str(second)!r})], name="second")
        again = build.load([Path({str(first)!r})], name="first")
        print("WHICH", a.which(), b.which(), b.only_second(), again.which(), again is a)
    """
    proc = python(script, clean_env(tmp_path, CXX=GXX))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "WHICH 1 2 3 1 True" in proc.stdout, proc.stdout + proc.stderr
