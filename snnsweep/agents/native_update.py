"""The spiking DQN in native code: the update (TD losses and weight gradients) and action selection.

`td_losses` + autograd (the torch path) moves the LIF state of a whole chunk of members through
memory at every update and multiplies binary spikes as dense matrices. The native kernel
(`native/spiking_td.cpp`) takes a member's batch rows in blocks, each phase (target forward,
online forward, backward) over the block with one weight matrix at a time, and a product with
spikes adds the weight rows of the neurons that fired. Action selection runs the same forward, one
observation per member, with no graph to compile. Same arithmetic (the kernel's sums run in a fixed
order, so results equal the torch path's up to float rounding), for CPU float32 spiking networks;
every other case keeps the torch path.

The shared library is built on first use with the system C++ compiler (a few seconds) and
cached under the compile cache (`snnsweep.agents.compiling`), keyed by the source, the compiler
flags and the CPU, so every Ray worker on a machine loads the same build.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

from snnsweep.agents.compiling import CACHE_ENV
from snnsweep.snn import SURROGATE_SCALE, SpikingNetwork, encode
from snnsweep.snn.neurons import readout_gains

SOURCE = Path(__file__).with_name("native") / "spiking_td.cpp"
# built into the same library: one build, one notice where it cannot build (snnsweep.agents.native_step)
STEP_SOURCE = Path(__file__).with_name("native") / "cartpole_step.cpp"
FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-shared", "-fPIC", "-std=c++17")
_F = ctypes.POINTER(ctypes.c_float)
_FF = ctypes.POINTER(_F)
_I64 = ctypes.POINTER(ctypes.c_int64)


class NativeUnavailable(RuntimeError):
    """The kernel cannot be built or loaded here (no compiler, a failed build): use the torch path."""


def _cpu_key() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def _cache_dir() -> Path:
    base = os.environ.get(CACHE_ENV) or os.path.join(tempfile.gettempdir(), "snnsweep-native")
    return Path(base) / "native"


_built_here = False  # whether this process compiled the library (rather than loading a cached build)


def built_now() -> bool:
    return _built_here


@functools.cache
def library() -> ctypes.CDLL:
    """The built kernel (built once per source, flags and CPU; raises NativeUnavailable)."""
    return build(SOURCE, STEP_SOURCE)


def build(path: Path, *more: Path) -> ctypes.CDLL:
    """The kernel built from the source at `path` (and `more` sources into the same library), cached
    by sources, flags and CPU (benchmarks build other revisions of it with this; training uses
    `library()`)."""
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        raise NativeUnavailable("no C++ compiler found")
    source = b"\0".join(p.read_bytes() for p in (path, *more))
    key = hashlib.sha256(source + " ".join((compiler, *FLAGS, _cpu_key())).encode()).hexdigest()[:16]
    target = _cache_dir() / f"spiking_td-{key}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        # build beside the target and rename: a concurrent worker never loads a half-written file
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
        os.close(fd)
        try:
            try:
                done = subprocess.run([compiler, *FLAGS, "-o", tmp, str(path), *map(str, more)],
                                      capture_output=True, text=True)
            except OSError as exc:  # the compiler named is not there or cannot run
                raise NativeUnavailable(f"the C++ compiler {compiler} cannot run: {exc.strerror or exc}") from None
            if done.returncode != 0:
                first = (done.stderr.strip().splitlines() or ["(no message)"])[0]
                raise NativeUnavailable(f"building the native update failed: {first[:200]}")
            os.replace(tmp, target)
            global _built_here
            _built_here = True
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    lib = ctypes.CDLL(str(target))
    _int, _ints, _i64 = ctypes.c_int, ctypes.POINTER(ctypes.c_int), _I64
    lib.snn_td_update.restype = ctypes.c_int
    lib.snn_td_update.argtypes = [_int, _int, _int, _ints, _int, _int, _FF, _FF, _FF, _FF, _FF, _F, _F, _F, _i64,
                                  _F, _F, _F, ctypes.c_float, ctypes.c_float, _F, _FF]
    if hasattr(lib, "snn_greedy"):  # an earlier revision's build (a benchmark's) may have the update alone
        lib.snn_greedy.restype = None
        lib.snn_greedy.argtypes = [_int, _int, _ints, _int, _int, _FF, _FF, _FF, _FF, _F, _F, _i64, _F]
    if hasattr(lib, "cartpole_dqn_step"):  # pointers as plain addresses: numpy arrays' .ctypes.data
        _p, _d, _i64v = ctypes.c_void_p, ctypes.c_double, ctypes.c_int64
        lib.cartpole_dqn_step.restype = ctypes.c_int
        lib.cartpole_dqn_step.argtypes = [_int, _p, _p, _p, _int, _p, _d, _d, _p, _p, _p, _int, _p, _p, _p,
                                          _p, _i64v, _p, _p, _int, _p, _p, _int, _p, _p]
    return lib


@functools.cache
def unavailable_reason() -> str | None:
    """Why the kernel cannot run here, or None; asked once per process, so a compiler that fails
    is not run again for every population."""
    try:
        library()
    except (NativeUnavailable, OSError) as exc:
        return str(exc)
    return None


def applies(net: torch.nn.Module, device: torch.device | str) -> bool:
    """Whether the native update computes this population's update: CPU float32 spiking networks."""
    return isinstance(net, SpikingNetwork) and net.matmul_dtype is None and torch.device(device).type == "cpu"


def usable(net: torch.nn.Module, device: torch.device | str) -> bool:
    """`applies` and the kernel builds here; where it applies but cannot build, one notice line
    (once per process) and False: the population trains on the torch path."""
    if not applies(net, device):
        return False
    reason = unavailable_reason()
    if reason is not None:
        _notice_once(reason)
        return False
    return True


@functools.cache
def _notice_once(reason: str) -> None:
    from snnsweep.agents.compiling import notice

    notice(f"the native update cannot run here ({reason}); training on the torch path")


def _ptr(t: torch.Tensor) -> _F:
    return ctypes.cast(t.data_ptr(), _F)


def _ptrs(ts: list[torch.Tensor]) -> _FF:
    return (_F * len(ts))(*[_ptr(t) for t in ts])


def _f32(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(torch.float32).contiguous()


class Arguments:
    """The kernels' arguments that stay fixed while a population trains: pointers into the online and
    target weights (float32 [M, in, out] per layer), the membranes (alpha, beta, theta per hidden
    layer [M, width]), the readout gains [M, T - 1] and the widths.

    The pointers stay valid while the tensors they point into live and keep their storage: Adam
    and target copies update the weights in place, so a working set builds this once and again
    only when its rows change (`WorkingSet.keep`). With `in_place`, weights that are not float32 and
    contiguous are refused (a float32 copy taken here would not see later updates); without it
    (arguments for one call) they are converted.
    """

    def __init__(self, net: SpikingNetwork, online: dict[str, torch.Tensor], buffers: dict[str, torch.Tensor],
                 target: dict[str, torch.Tensor] | None = None, in_place: bool = False) -> None:
        layers = len(net.sizes) - 1
        weights = _in_place if in_place else _f32
        self.online = [weights(online[f"weights.{i}"]) for i in range(layers)]
        self.target = None if target is None else [weights(target[f"weights.{i}"]) for i in range(layers)]
        self.members = self.online[0].shape[0]
        self.hidden = layers - 1
        self.membranes = [[_f32(buffers[f"{k}_{li}"].reshape(self.members, -1)) for li in range(self.hidden)]
                          for k in ("alpha", "beta", "theta")]
        gains = torch.stack(readout_gains(buffers["readout_alpha"], buffers["readout_beta"], net.sim_time - 1), dim=1)
        self.gains = _f32(gains.reshape(self.members, net.sim_time - 1))
        self.width = (ctypes.c_int * len(net.sizes))(*net.sizes)
        self.online_ptrs = _ptrs(self.online)
        self.target_ptrs = None if self.target is None else _ptrs(self.target)
        self.membrane_ptrs = [_ptrs(p) for p in self.membranes]
        self.gains_ptr = _ptr(self.gains)
        self.updates, self.chip = net.sim_time - 1, int(net.timing == "chip")
        # the kernels' outputs, allocated on first use and overwritten by every call: a working set
        # calls them at every step, where allocating and casting pointers cost more than the kernel
        self._greedy_out: tuple[torch.Tensor, torch.Tensor, _I64, _F] | None = None
        self._update_out: tuple[torch.Tensor, list[torch.Tensor], torch.Tensor, _F, _FF, _F] | None = None

    def greedy_outputs(self) -> tuple[torch.Tensor, torch.Tensor, _I64, _F]:
        """(actions [M] int64, spikes [M, L], their pointers)."""
        if self._greedy_out is None:
            actions, spikes = torch.empty(self.members, dtype=torch.int64), torch.empty(self.members, self.hidden)
            self._greedy_out = (actions, spikes, ctypes.cast(actions.data_ptr(), _I64), _ptr(spikes))
        return self._greedy_out

    def update_outputs(self) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor, _F, _FF, _F]:
        """(losses [M], weight gradients like the online weights, member weights [M] of ones, their pointers)."""
        if self._update_out is None:
            losses, grads, weight = torch.empty(self.members), [torch.empty_like(w) for w in self.online], torch.ones(self.members)
            self._update_out = (losses, grads, weight, _ptr(losses), _ptrs(grads), _ptr(weight))
        return self._update_out


def _in_place(t: torch.Tensor) -> torch.Tensor:
    t = t.detach()
    if t.dtype != torch.float32 or not t.is_contiguous():
        raise ValueError("the native kernels read weights in place: they must be float32 and contiguous")
    return t


def greedy_actions(net: SpikingNetwork, tensors: dict[str, torch.Tensor], x: torch.Tensor,
                   args: Arguments | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """argmax_a Q [M] for one encoded observation per member [M, 1, obs'], and the hidden spikes per
    member and layer [M, L], as `snnsweep.agents.dqn.greedy_actions` computes them. `args`: this
    population's `Arguments` (built from `tensors` when not given); the tensors returned are then its
    buffers, which the next call overwrites."""
    a = args or Arguments(net, tensors, tensors)
    obs = x.reshape(a.members, -1)
    if obs.dtype != torch.float32 or not obs.is_contiguous():
        obs = _f32(obs)
    actions, spikes, actions_ptr, spikes_ptr = a.greedy_outputs()
    library().snn_greedy(a.members, a.hidden, a.width, a.updates, a.chip, a.online_ptrs, *a.membrane_ptrs,
                         a.gains_ptr, _ptr(obs), actions_ptr, spikes_ptr)
    return actions, spikes


def td_update(
    net: SpikingNetwork,
    online: dict[str, torch.Tensor],
    target: dict[str, torch.Tensor],
    buffers: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    gamma: float,
    encoding: str,
    lib: ctypes.CDLL | None = None,
    args: Arguments | None = None,
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """(per-member TD losses [M], d(sum of losses)/d weights.l [M, in, out] per layer), as
    `td_losses(...).sum().backward()` computes them; online/target hold the weights by state-dict name.
    `lib`: another build of the kernel (`build`), for benchmarks; by default `library()`. `args`: this
    population's `Arguments` with its target weights (built from the dicts when not given); the losses
    and gradients returned are then its buffers, which the next call overwrites."""
    a = args or Arguments(net, online, buffers, target)
    x, x_next = _f32(encode(batch["obs"], encoding)), _f32(encode(batch["next_obs"], encoding))
    action = batch["action"].detach().to(torch.int64).contiguous()
    reward, terminated = _f32(batch["reward"]), _f32(batch["terminated"])
    rows = batch["reward"].shape[1]
    losses, grads, _, losses_ptr, grads_ptr, weight_ptr = a.update_outputs()
    status = (lib or library()).snn_td_update(
        a.members, rows, a.hidden, a.width, a.updates, a.chip, a.online_ptrs, a.target_ptrs, *a.membrane_ptrs,
        a.gains_ptr, _ptr(x), _ptr(x_next), ctypes.cast(action.data_ptr(), _I64),
        _ptr(reward), _ptr(terminated), weight_ptr, float(gamma), float(SURROGATE_SCALE), losses_ptr, grads_ptr)
    if status != 0:
        raise ValueError("an action index is outside the network's outputs")
    return losses, grads
