"""torch.compile for training: on where it pays, cached across runs, eager where it cannot run.

A compiled DQN update is 3-5x the eager one on CPU (inductor fuses the LIF chain), but compiling
one shape costs 15-50 s here. So `"auto"` (the default of every sweep and of `snnsweep train`)
compiles a population only when its training outlasts its compilation, the compiled artefacts go
to a cache folder that outlives the process (`use_cache_under`: the storage folder), and a machine
where compilation cannot run (no C++ compiler, a device inductor does not support) trains eagerly
after one notice line instead of failing.
"""
from __future__ import annotations

import functools
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"  # inductor's FX-graph and autograd caches live here
CACHE_FOLDER = "compile-cache"


def is_mode(mode: Any) -> bool:
    return isinstance(mode, bool) or mode == "auto"


def check_mode(mode: Any) -> None:
    if not is_mode(mode):
        raise ValueError(f"compile must be true, false or \"auto\", got {mode!r}")


def use_cache_under(folder: str | Path) -> Path | None:
    """Point inductor's cache at <folder>/compile-cache, unless the user already chose one.

    Set in the driver's environment before Ray starts, so embedded Ray workers inherit it; a
    second sweep (or a resume) of the same shapes then loads its kernels instead of compiling.
    Returns the folder in use, or None if it cannot be created (inductor keeps its default).
    """
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    path = Path(folder) / CACHE_FOLDER
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    os.environ[CACHE_ENV] = str(path.resolve())
    return path


@functools.cache
def compile_unavailable(device: str) -> str | None:
    """Why torch.compile cannot run on `device` here (None: it can), found by compiling a tiny function."""
    import torch

    try:
        probe = torch.compile(lambda x: (x * 2.0 + 1.0).sin())
        probe(torch.ones(4, device=device))
    except Exception as exc:  # any failure here means: train eagerly
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        return f"{type(exc).__name__}: {first}"[:300]
    return None


NOTICES: list[str] = []  # every notice this process gave, in order: a worker sends its new ones to the driver
_shown: set[str] = set()


def notice(message: str) -> None:
    NOTICES.append(message)
    show_notice(message)


def show_notice(message: str) -> None:
    """A notice on this process's stderr, once: a Ray worker's stderr does not reach the terminal, so the
    driver shows the notices its workers send back through here too (in-process ones are not repeated)."""
    if message not in _shown:
        _shown.add(message)
        print(f"notice: {message}", file=sys.stderr, flush=True)


def decide(mode: Any, pays: bool, device: torch.device | str) -> tuple[bool, str | None]:
    """(compile or not, the notice to print when compilation was wanted but cannot run)."""
    import torch

    check_mode(mode)
    wanted = mode is True or (mode == "auto" and pays)
    if not wanted:
        return False, None
    reason = compile_unavailable(str(torch.device(device)))
    if reason is not None:
        return False, f"torch.compile cannot run on {torch.device(device)} here ({reason}); training eagerly"
    return True, None


class CompiledOrEager:
    """`torch.compile(fn)` that falls back to `fn` itself, with one notice line, if compiling fails later
    (the probe in `decide` catches a missing compiler; this catches a graph inductor cannot handle)."""

    def __init__(self, fn: Callable[..., Any], enabled: bool) -> None:
        import torch

        self.fn = fn
        self.compiled: Callable[..., Any] | None = torch.compile(fn) if enabled else None
        self.first_call_s: float | None = None  # wall time of the first call: compiling (or loading the cache) + one run

    @property
    def active(self) -> bool:
        return self.compiled is not None

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.compiled is None:
            return self.fn(*args, **kwargs)
        import torch

        start = time.perf_counter()
        try:
            out = self.compiled(*args, **kwargs)
            if self.first_call_s is None:
                self.first_call_s = time.perf_counter() - start
            return out
        except torch._dynamo.exc.TorchDynamoException as exc:
            self.compiled = None
            notice(f"torch.compile failed for {self.fn.__name__} ({type(exc).__name__}); training eagerly")
            return self.fn(*args, **kwargs)


def compile_seconds(*fns: CompiledOrEager) -> float | None:
    """Wall time of the compiled functions' first calls (compiling or loading cached kernels, plus one run
    each); None when none of them compiled or ran yet."""
    firsts = [f.first_call_s for f in fns if f.active and f.first_call_s is not None]
    return sum(firsts) if firsts else None
