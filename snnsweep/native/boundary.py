"""Every entry point of the native library, declared once: its arguments by name, in the C order,
with their types and the shapes of the arrays in terms of the other arguments.

A call goes through `Library`, by keyword only, and is checked before the native code runs: a
missing, extra or positional argument is a TypeError, and so is a scalar of the wrong kind or an
array of the wrong dtype; an array of the wrong shape, not C-contiguous, off the CPU or read-only
where the code writes is a ValueError. A misordered argument therefore raises instead of
corrupting memory. Arrays are numpy arrays or CPU torch tensors alike; a list of arrays (the C
side's `float* const*`) is a list, or a `Pointers` built once for arrays that keep their storage.
Constants the C++ needs (replay columns, the number of actions, the reward, the physics) are
arguments too, so they are written down once, in Python.

Adding an entry point is one `declare(...)`: `Library` binds every declared one and refuses a
library that lacks any (`NativeUnavailable`: the caller falls back to the torch path).
"""
from __future__ import annotations

import ctypes
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from snnsweep.native.build import NativeUnavailable

# a dimension: a number, the name of an int argument or of a size shared by several arrays (bound
# by the first array that has it), or a function of the sizes bound so far
Dim = int | str | Callable[[Mapping[str, Any]], int]


@dataclass(frozen=True)
class Scalar:
    ctype: type
    kind: type  # the Python type accepted: int or float (a bool is not an int here)

    def check(self, entry: str, name: str, value: Any) -> Any:
        if type(value) is not self.kind and not (self.kind is float and isinstance(value, float)):
            raise TypeError(f"{entry}: {name} must be {self.kind.__name__}, got {type(value).__name__}")
        if self.kind is int:
            bits = 8 * ctypes.sizeof(self.ctype)
            if not -(1 << (bits - 1)) <= value < 1 << (bits - 1):
                raise ValueError(f"{entry}: {name} = {value} does not fit a {bits}-bit integer")
        return value


INT = Scalar(ctypes.c_int, int)
INT64 = Scalar(ctypes.c_int64, int)
FLOAT = Scalar(ctypes.c_float, float)
DOUBLE = Scalar(ctypes.c_double, float)

_TORCH_DTYPES = {"float32": torch.float32, "float64": torch.float64, "int64": torch.int64, "int32": torch.int32,
                 "uint8": torch.uint8}


def _address(entry: str, name: str, value: Any, dtype: str, shape: tuple[Dim, ...], writes: bool,
             dims: dict[str, Any]) -> int:
    """The data address of one array argument, after checking its kind, dtype, layout and shape
    (binding the shared sizes it names)."""
    if type(value) is np.ndarray:
        if value.dtype.name != dtype:
            raise TypeError(f"{entry}: {name} must be {dtype}, got {value.dtype.name}")
        if not value.flags.c_contiguous:
            raise ValueError(f"{entry}: {name} must be C-contiguous")
        if writes and not value.flags.writeable:
            raise ValueError(f"{entry}: {name} is written by the native code but is read-only")
        sizes, address = value.shape, value.ctypes.data
    elif isinstance(value, torch.Tensor):
        if value.dtype is not _TORCH_DTYPES[dtype]:
            raise TypeError(f"{entry}: {name} must be {dtype}, got {value.dtype}")
        if value.device.type != "cpu" or not value.is_contiguous():
            raise ValueError(f"{entry}: {name} must be a contiguous CPU tensor")
        sizes, address = tuple(value.shape), value.data_ptr()
    else:
        raise TypeError(f"{entry}: {name} must be a numpy array or a torch tensor, got {type(value).__name__}")
    if len(sizes) != len(shape):
        raise ValueError(f"{entry}: {name} has shape {tuple(sizes)}, expected {len(shape)} dimensions")
    for axis, (size, dim) in enumerate(zip(sizes, shape)):
        if isinstance(dim, str):
            expected = dims.setdefault(dim, size)
        else:
            expected = dim if isinstance(dim, int) else dim(dims)
        if size != expected:
            raise ValueError(f"{entry}: {name} has shape {tuple(sizes)}: axis {axis} should be {expected}"
                             + (f" ({dim})" if isinstance(dim, str) else ""))
    return address


@dataclass(frozen=True)
class Array:
    """A pointer to one array (`T*`): its dtype, its shape, whether the C side writes it, whether it
    may be None (a null pointer), whether its values size other arguments (bound under its name)."""

    dtype: str
    shape: tuple[Dim, ...]
    writes: bool = False
    optional: bool = False
    sizes_others: bool = False

    def check(self, entry: str, name: str, value: Any, dims: dict[str, Any]) -> int | None:
        if value is None and self.optional:
            return None
        address = _address(entry, name, value, self.dtype, self.shape, self.writes, dims)
        if self.sizes_others:
            dims[name] = value.tolist()
        return address


class Pointers:
    """The C array of data addresses for a list of arrays (`float* const*`), built once: pass it
    where the arrays keep their storage between calls (weights updated in place). Each call
    checks the arrays again and rebuilds the addresses where one moved."""

    def __init__(self, arrays: Sequence[Any]) -> None:
        self.arrays = list(arrays)
        self._addresses: tuple[int, ...] | None = None
        self._table: ctypes.Array | None = None

    def table(self, addresses: tuple[int, ...]) -> int:
        if addresses != self._addresses:
            self._table = (ctypes.c_void_p * max(len(addresses), 1))(*addresses)
            self._addresses = addresses
        return ctypes.addressof(self._table)


@dataclass(frozen=True)
class Arrays:
    """A pointer to `count` array pointers (`T* const*`), array i of shape `shape(dims, i)`."""

    dtype: str
    count: Dim
    shape: Callable[[Mapping[str, Any], int], tuple[Dim, ...]]
    writes: bool = False

    def check(self, entry: str, name: str, value: Any, dims: dict[str, Any]) -> tuple[int, Pointers]:
        pointers = value if isinstance(value, Pointers) else Pointers(value) if isinstance(value, list | tuple) else None
        if pointers is None:
            raise TypeError(f"{entry}: {name} must be a list of arrays or Pointers, got {type(value).__name__}")
        count = self.count if isinstance(self.count, int) else dims[self.count] if isinstance(self.count, str) \
            else self.count(dims)
        if len(pointers.arrays) != count:
            raise ValueError(f"{entry}: {name} holds {len(pointers.arrays)} arrays, expected {count}")
        addresses = tuple(_address(entry, f"{name}[{i}]", a, self.dtype, self.shape(dims, i), self.writes, dims)
                          for i, a in enumerate(pointers.arrays))
        return pointers.table(addresses), pointers  # the Pointers kept alive until the call returns


Argument = Scalar | Array | Arrays


class EntryPoint:
    """One native function: its name, its return type (a Scalar or None) and its arguments in C order."""

    def __init__(self, name: str, returns: Scalar | None, arguments: dict[str, Argument]) -> None:
        self.name, self.returns, self.arguments = name, returns, arguments
        self.names = frozenset(arguments)
        self.scalars = [(n, a) for n, a in arguments.items() if isinstance(a, Scalar)]
        self.argtypes = [a.ctype if isinstance(a, Scalar) else ctypes.c_void_p for a in arguments.values()]

    def bind(self, function: Any) -> Callable[..., Any]:
        """`function` (a symbol of a loaded library) called through the checks."""
        function.argtypes = self.argtypes
        function.restype = None if self.returns is None else self.returns.ctype
        entry, arguments, names, scalars = self.name, self.arguments, self.names, self.scalars

        def call(**kwargs: Any) -> Any:
            if kwargs.keys() != names:
                missing, extra = sorted(names - kwargs.keys()), sorted(kwargs.keys() - names)
                raise TypeError(f"{entry}: " + "; ".join(
                    ([f"missing argument(s) {', '.join(missing)}"] if missing else [])
                    + ([f"unexpected argument(s) {', '.join(extra)}"] if extra else [])))
            dims = {n: s.check(entry, n, kwargs[n]) for n, s in scalars}  # the sizes arrays are checked against
            values, alive = [], []
            for n, a in arguments.items():
                if isinstance(a, Scalar):
                    values.append(kwargs[n])
                elif isinstance(a, Array):
                    values.append(a.check(entry, n, kwargs[n], dims))
                else:
                    table, pointers = a.check(entry, n, kwargs[n], dims)
                    values.append(table)
                    alive.append(pointers)
            return function(*values)

        call.__name__ = call.__qualname__ = entry
        return call


ENTRY_POINTS: dict[str, EntryPoint] = {}


def declare(name: str, returns: Scalar | None = None, **arguments: Argument) -> EntryPoint:
    """Declare a native function (arguments in the order of its C signature) for `Library` to bind."""
    if name in ENTRY_POINTS:
        raise ValueError(f"{name} is declared twice")
    ENTRY_POINTS[name] = entry = EntryPoint(name, returns, arguments)
    return entry


class Library:
    """A loaded native library with each of `entries` (default: every declared one) as a checked,
    keyword-only method; NativeUnavailable where the library lacks one."""

    def __init__(self, cdll: ctypes.CDLL, entries: Sequence[str] | None = None) -> None:
        self.cdll = cdll
        for name in ENTRY_POINTS if entries is None else entries:
            try:
                function = getattr(cdll, name)
            except AttributeError:
                raise NativeUnavailable(f"the native library {cdll._name} has no entry point {name}") from None
            setattr(self, name, ENTRY_POINTS[name].bind(function))


# the shapes of the spiking network's arrays, from `hidden` and the widths (input, hidden..., output)
def _layer(d: Mapping[str, Any], i: int) -> tuple[Dim, ...]:
    return "P", d["width"][i], d["width"][i + 1]  # weights i: [P, in, out]


def _membrane(d: Mapping[str, Any], i: int) -> tuple[Dim, ...]:
    return "P", d["width"][i + 1]  # hidden layer i: [P, width]


def _layers(d: Mapping[str, Any]) -> int:
    return d["hidden"] + 1


def _widths(d: Mapping[str, Any]) -> int:
    return d["hidden"] + 2


def _inputs(d: Mapping[str, Any]) -> int:
    return d["width"][0]


_NETWORK = dict(  # a population of spiking Q-networks: widths, timing, weights and membranes
    width=Array("int32", (_widths,), sizes_others=True), updates=INT, chip=INT,
)
_MEMBRANES = dict(alpha=Arrays("float32", "hidden", _membrane), beta=Arrays("float32", "hidden", _membrane),
                  theta=Arrays("float32", "hidden", _membrane), gains=Array("float32", ("P", "updates")))

SNN_TD_UPDATE = declare(
    "snn_td_update", INT,  # 1: an action outside the outputs (nothing written past that member)
    P=INT, B=INT, hidden=INT, **_NETWORK,
    online=Arrays("float32", _layers, _layer), target=Arrays("float32", _layers, _layer), **_MEMBRANES,
    x=Array("float32", ("P", "B", _inputs)), x_next=Array("float32", ("P", "B", _inputs)),
    action=Array("int64", ("P", "B")), reward=Array("float32", ("P", "B")), terminated=Array("float32", ("P", "B")),
    weight=Array("float32", ("P",)), gamma=FLOAT, surrogate=FLOAT,
    losses=Array("float32", ("P",), writes=True), grad=Arrays("float32", _layers, _layer, writes=True),
)

SNN_GREEDY = declare(
    "snn_greedy", None,
    P=INT, hidden=INT, **_NETWORK, weights=Arrays("float32", _layers, _layer), **_MEMBRANES,
    x=Array("float32", ("P", _inputs)), action=Array("int64", ("P",), writes=True),
    spikes=Array("float32", ("P", "hidden"), writes=True),
)

CARTPOLE_DQN_STEP = declare(
    "cartpole_dqn_step", INT,  # how many episodes ended; -1: a member row outside the population
    M=INT, P=INT, rows=Array("int64", ("M",)),
    uv=Array("float64", ("P", "block", 2)), uv_pos=Array("int64", ("P",), writes=True), block=INT,
    epsilon=Array("float64", ("P",), writes=True), eps_end=DOUBLE, eps_decay=DOUBLE,
    greedy=Array("int64", ("M",)), actions=INT,
    state=Array("float64", ("P", 4), writes=True), elapsed=Array("int64", ("P",), writes=True), max_steps=INT,
    physics=Array("float64", (9,)), reward=DOUBLE,
    obs=Array("float32", ("P", 4), writes=True), episode_return=Array("float64", ("P",), writes=True),
    replay=Array("float32", ("P", "capacity", "columns"), writes=True), capacity=INT64, columns=INT,
    position=Array("int64", ("P",), writes=True), size=Array("int64", ("P",), writes=True),
    truncation_as_terminal=INT,
    spikes=Array("float32", ("M", "layers"), optional=True), spike_totals=Array("float64", ("P", "layers"), writes=True),
    layers=INT, action=Array("int64", ("M",), writes=True), ended=Array("uint8", ("M",), writes=True),
)
