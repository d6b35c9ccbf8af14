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

Every dimension is a number or a function of the scalar arguments (and of `Ints`, tuples such as
the layer widths), so the expected shapes are worked out once per distinct set of scalars and
each call compares each array against them: a few attribute reads per array, as the kernels run
at every environment step.

Adding an entry point is one `declare(...)`: `Library` binds every declared one and refuses a
library that lacks any (`NativeUnavailable`: the caller falls back to the torch path).
"""
from __future__ import annotations

import ctypes
import keyword
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from snnsweep.native.build import NativeUnavailable

# a dimension: a number, the name of a scalar argument, or a function of the scalar arguments
Dim = int | str | Callable[[Mapping[str, Any]], int]


@dataclass(frozen=True)
class Scalar:
    ctype: type
    kind: type  # the Python type accepted, exactly: int or float (a bool or a numpy number is refused)

    def check(self, entry: str, name: str, value: Any) -> None:
        if type(value) is not self.kind:
            raise TypeError(f"{entry}: {name} must be {self.kind.__name__}, got {type(value).__name__}")
        if self.kind is int:
            bits = 8 * ctypes.sizeof(self.ctype)
            if not -(1 << (bits - 1)) <= value < 1 << (bits - 1):
                raise ValueError(f"{entry}: {name} = {value} does not fit a {bits}-bit integer")


INT = Scalar(ctypes.c_int, int)
INT64 = Scalar(ctypes.c_int64, int)
FLOAT = Scalar(ctypes.c_float, float)
DOUBLE = Scalar(ctypes.c_double, float)


@dataclass(frozen=True)
class Ints:
    """A pointer to `count` C ints (`const int*`), passed as a tuple of Python ints: immutable, so
    its C copy is made once per distinct value; shapes may depend on it (by its name)."""

    count: Dim


_NUMPY = {name: np.dtype(name) for name in ("float32", "float64", "int64", "int32", "uint8")}
_TORCH = {"float32": torch.float32, "float64": torch.float64, "int64": torch.int64, "int32": torch.int32,
          "uint8": torch.uint8}
# numpy arrays' data addresses by id: `.ctypes.data` costs a microsecond and an array's buffer does
# not move while it lives (the entry goes when the array does)
_addresses: dict[int, tuple[weakref.ref, int]] = {}


def _numpy_address(a: np.ndarray) -> int:
    hit = _addresses.get(id(a))
    if hit is not None and hit[0]() is a:
        return hit[1]
    key, address = id(a), a.ctypes.data
    _addresses[key] = (weakref.ref(a, lambda _, key=key: _addresses.pop(key, None)), address)
    return address


def _address(entry: str, name: str, value: Any, spec: tuple[str, tuple[int, ...], bool]) -> int:
    """The data address of one array argument of spec (dtype, shape, whether the C side writes it);
    raises TypeError or ValueError naming what is wrong."""
    dtype, shape, writes = spec
    if type(value) is np.ndarray:
        if value.dtype is _NUMPY[dtype] and value.shape == shape:
            flags = value.flags
            if flags.c_contiguous and (not writes or flags.writeable):
                return _numpy_address(value)
        if value.dtype != _NUMPY[dtype]:
            raise TypeError(f"{entry}: {name} must be {dtype}, got {value.dtype.name}")
        if not value.flags.c_contiguous:
            raise ValueError(f"{entry}: {name} must be C-contiguous")
        if writes and not value.flags.writeable:
            raise ValueError(f"{entry}: {name} is written by the native code but is read-only")
    elif isinstance(value, torch.Tensor):
        if value.dtype is _TORCH[dtype] and value.shape == shape and value.is_contiguous() and value.is_cpu:
            return value.data_ptr()
        if value.dtype is not _TORCH[dtype]:
            raise TypeError(f"{entry}: {name} must be {dtype}, got {value.dtype}")
        if not value.is_cpu or not value.is_contiguous():
            raise ValueError(f"{entry}: {name} must be a contiguous CPU tensor")
    else:
        raise TypeError(f"{entry}: {name} must be a numpy array or a torch tensor, got {type(value).__name__}")
    if tuple(value.shape) != shape:
        raise ValueError(f"{entry}: {name} has shape {tuple(value.shape)}, expected {shape}")
    return _numpy_address(value) if type(value) is np.ndarray else value.data_ptr()  # a dtype equal but not identical


def _size(dim: Dim, dims: Mapping[str, Any]) -> int:
    return dim if isinstance(dim, int) else dims[dim] if isinstance(dim, str) else dim(dims)


@dataclass(frozen=True)
class Array:
    """A pointer to one array (`T*`): its dtype, its shape, whether the C side writes it, whether it
    may be None (a null pointer)."""

    dtype: str
    shape: tuple[Dim, ...]
    writes: bool = False
    optional: bool = False


class Pointers:
    """The C array of data addresses for a list of arrays (`float* const*`), built once: pass it
    where the arrays keep their storage between calls (weights updated in place). Each call
    checks the arrays again and rebuilds the addresses where one moved."""

    def __init__(self, arrays: Sequence[Any]) -> None:
        self.arrays = list(arrays)
        self._addresses: list[int] | None = None
        self._table: ctypes.Array | None = None

    def table(self, addresses: list[int]) -> int:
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


Argument = Scalar | Ints | Array | Arrays
# what the generated call functions use besides their parameters (EntryPoint.bind)
_GENERATED_NAMES = frozenset({"function", "plans", "plan", "new_plan", "entry", "address", "table", "pointers"})


class EntryPoint:
    """One native function: its name, its return type (a Scalar or None) and its arguments in C order."""

    def __init__(self, name: str, returns: Scalar | None, arguments: dict[str, Argument]) -> None:
        bad = [n for n in (name, *arguments) if not n.isidentifier() or keyword.iskeyword(n) or n in _GENERATED_NAMES]
        if bad:  # the names become a generated function's parameters
            raise ValueError(f"{name}: {', '.join(bad)} cannot name a native function or argument")
        self.name, self.returns, self.arguments = name, returns, arguments
        self.scalars = [(n, a) for n, a in arguments.items() if isinstance(a, Scalar)]
        self.keys = tuple(n for n, a in arguments.items() if isinstance(a, Scalar | Ints))  # what shapes depend on
        self.argtypes = [a.ctype if isinstance(a, Scalar) else ctypes.c_void_p for a in arguments.values()]
        self._plans: dict[tuple, list[Any]] = {}

    def _plan(self, kwargs: Mapping[str, Any]) -> list[Any]:
        """Per argument, in C order, what a call checks it against: None for a scalar, the C address
        of an Ints' copy, (dtype, shape, writes) of an Array, (label, (dtype, shape, writes)) per array of Arrays; for
        these scalar and Ints values (checked here, once per distinct set: raises where they are wrong)."""
        entry = self.name
        for n, scalar in self.scalars:
            scalar.check(entry, n, kwargs[n])
        dims = {n: kwargs[n] for n in self.keys}
        plan: list[Any] = []
        for n, a in self.arguments.items():
            if isinstance(a, Scalar):
                plan.append(None)
            elif isinstance(a, Ints):
                value = kwargs[n]
                if type(value) is not tuple or not all(type(v) is int for v in value):
                    raise TypeError(f"{entry}: {n} must be a tuple of ints, got {type(value).__name__}")
                if len(value) != _size(a.count, dims):
                    raise ValueError(f"{entry}: {n} holds {len(value)} numbers, expected {_size(a.count, dims)}")
                copy = (ctypes.c_int * max(len(value), 1))(*value)
                plan.append(ctypes.addressof(copy))
                dims[f"{n} (C copy)"] = copy  # kept alive with the plan
            elif isinstance(a, Array):
                plan.append((a.dtype, tuple(_size(d, dims) for d in a.shape), a.writes))
            else:
                plan.append([(f"{n}[{i}]", (a.dtype, tuple(_size(d, dims) for d in a.shape(dims, i)), a.writes))
                             for i in range(_size(a.count, dims))])
        plan.append(dims)
        return plan

    def _new_plan(self, kwargs: Mapping[str, Any]) -> list[Any]:
        plan = self._plan(kwargs)  # raises on wrong scalars
        if len(self._plans) >= 4096:  # a long-lived worker trains many populations: forget the old ones
            self._plans.clear()
        self._plans[tuple(kwargs[n] for n in self.keys)] = plan
        return plan

    def bind(self, function: Any) -> Callable[..., Any]:
        """`function` (a symbol of a loaded library) behind a generated keyword-only function that
        checks each argument (generated, as dataclasses generates __init__, because these calls
        run at every environment step: a loop over declarations costs several times the kernel)."""
        function.argtypes = self.argtypes
        function.restype = None if self.returns is None else self.returns.ctype
        names = list(self.arguments)
        kinds = " or ".join(f"type({n}) is not {a.kind.__name__}" for n, a in self.scalars)
        key = "".join(f"{n}, " for n in self.keys)
        converted, lists = [], []
        for i, (n, a) in enumerate(self.arguments.items()):
            if isinstance(a, Scalar):
                converted.append(n)
            elif isinstance(a, Ints):
                converted.append(f"plan[{i}]")
            elif isinstance(a, Array):
                check = f"address(entry, {n!r}, {n}, plan[{i}])"
                converted.append(f"None if {n} is None else {check}" if a.optional else check)
            else:
                lists.append(f"    {n} = pointers(entry, {n!r}, {n})  # held until the call returns")
                converted.append(f"table(entry, {n!r}, {n}, plan[{i}])")
        source = "\n".join([
            f"def {self.name}(*, {', '.join(names)}):",
            *([f"    if {kinds}:", "        plan = new_plan(locals())  # raises: a scalar of the wrong kind"]
              if kinds else []),
            "    try:",
            f"        plan = plans[({key})]",
            "    except (KeyError, TypeError):  # a new set of sizes, or an unhashable value where a tuple belongs",
            "        plan = new_plan(locals())",
            *lists,
            f"    return function({', '.join(converted)})",
        ])
        namespace = dict(function=function, plans=self._plans, new_plan=self._new_plan, entry=self.name,
                         address=_address, table=_table, pointers=_pointers)
        exec(compile(source, f"<native boundary: {self.name}>", "exec"), namespace)
        return namespace[self.name]


def _pointers(entry: str, name: str, value: Any) -> Pointers:
    if type(value) is Pointers:
        return value
    if not isinstance(value, list | tuple):
        raise TypeError(f"{entry}: {name} must be a list of arrays or Pointers, got {type(value).__name__}")
    return Pointers(value)


def _table(entry: str, name: str, value: Pointers, items: list[tuple[str, tuple[str, tuple[int, ...], bool]]]) -> int:
    """The address of the pointer table of a list of arrays, each checked against its (label, spec)."""
    arrays = value.arrays
    if len(arrays) != len(items):
        raise ValueError(f"{entry}: {name} holds {len(arrays)} arrays, expected {len(items)}")
    return value.table([_address(entry, label, a, spec) for a, (label, spec) in zip(arrays, items)])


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


_NETWORK = dict(width=Ints(_widths), updates=INT, chip=INT)  # widths (input, hidden..., output), timing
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

def _outputs(d: Mapping[str, Any]) -> int:
    return d["width"][d["hidden"] + 1]


SNN_FORWARD = declare(  # a spiking actor's readout membranes for B rows per member (TD3)
    "snn_forward", None,
    P=INT, B=INT, hidden=INT, **_NETWORK, weights=Arrays("float32", _layers, _layer), **_MEMBRANES,
    x=Array("float32", ("P", "B", _inputs)), out=Array("float32", ("P", "B", _outputs), writes=True),
    spikes=Array("float32", ("P", "B", "hidden"), writes=True, optional=True),
)

SNN_BACKWARD = declare(  # its weight gradients from dL/d readout (TD3's actor loss)
    "snn_backward", None,
    P=INT, B=INT, hidden=INT, **_NETWORK, weights=Arrays("float32", _layers, _layer), **_MEMBRANES,
    x=Array("float32", ("P", "B", _inputs)), g_out=Array("float32", ("P", "B", _outputs)), surrogate=FLOAT,
    grad=Arrays("float32", _layers, _layer, writes=True),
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
