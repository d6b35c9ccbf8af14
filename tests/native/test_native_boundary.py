"""The typed native boundary: every entry point is called by keyword and checked first, so a missing,
extra, positional, swapped or misshapen argument raises before the native code runs (its outputs
are untouched), and keywords in any order give the same numbers."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from snnsweep.agents import native_update
from snnsweep.agents.dqn import DQNMember, DQNPopulation, DQNSettings, build_q_network
from snnsweep.agents.native_step import NativeStep
from snnsweep.native import boundary, build
from snnsweep.snn import Membrane

MEMBERS = [DQNMember(Membrane(0.3 + 0.1 * i, 0.4, 0.2, sigma=0.1 * (i % 2)), seed=i) for i in range(3)]
ROWS = 16


def td_arguments() -> dict[str, object]:
    """snn_td_update's keyword arguments for a random batch, the outputs filled with NaN."""
    settings = DQNSettings(sim_time=4, hidden=(32, 24))
    net = build_q_network(settings, MEMBERS)
    params, buffers = dict(net.named_parameters()), dict(net.named_buffers())
    target = {n: p.detach() * 1.1 for n, p in params.items()}
    g = torch.Generator().manual_seed(0)
    P = len(MEMBERS)
    batch = {"obs": torch.randn(P, ROWS, 4, generator=g), "next_obs": torch.randn(P, ROWS, 4, generator=g),
             "action": torch.randint(0, 2, (P, ROWS), generator=g).float(),
             "reward": torch.ones(P, ROWS), "terminated": (torch.rand(P, ROWS, generator=g) < 0.1).float()}
    kwargs = native_update.td_update_arguments(net, params, target, buffers, batch, 0.99, settings.encoding)
    kwargs["losses"].fill_(float("nan"))
    for grad in kwargs["grad"].arrays:
        grad.fill_(float("nan"))
    return kwargs


def untouched(kwargs: dict[str, object]) -> bool:
    return bool(kwargs["losses"].isnan().all()) and all(g.isnan().all() for g in kwargs["grad"].arrays)


def test_every_entry_point_is_declared_and_bound():
    lib = native_update.library()
    assert set(boundary.ENTRY_POINTS) == {"snn_td_update", "snn_greedy", "snn_forward", "snn_backward", "cartpole_dqn_step"}
    for name in boundary.ENTRY_POINTS:
        assert callable(getattr(lib, name))
    with pytest.raises(ValueError, match="declared twice"):
        boundary.declare("snn_greedy", boundary.INT, n=boundary.INT)


def test_a_missing_extra_or_positional_argument_raises_before_the_kernel_runs():
    lib, kwargs = native_update.library(), td_arguments()
    missing = {k: v for k, v in kwargs.items() if k != "gamma"}
    with pytest.raises(TypeError, match=r"^snn_td_update\(\) missing 1 required keyword-only argument: 'gamma'$"):
        lib.snn_td_update(**missing)
    with pytest.raises(TypeError, match=r"^snn_td_update\(\) got an unexpected keyword argument 'lr'$"):
        lib.snn_td_update(**kwargs, lr=1e-3)
    with pytest.raises(TypeError, match=r"unexpected keyword argument 'scale'"):
        lib.snn_td_update(**{("scale" if k == "surrogate" else k): v for k, v in kwargs.items()})
    with pytest.raises(TypeError, match=r"takes 0 positional arguments but 22 were given"):
        lib.snn_td_update(*kwargs.values())  # positional: the order is not trusted at all
    assert untouched(kwargs)


def test_keywords_in_any_order_give_the_same_numbers():
    lib = native_update.library()
    declared, shuffled = td_arguments(), td_arguments()
    assert lib.snn_td_update(**declared) == 0
    order = list(shuffled)
    np.random.default_rng(1).shuffle(order)
    assert order != list(shuffled)
    assert lib.snn_td_update(**{k: shuffled[k] for k in order}) == 0
    assert torch.equal(declared["losses"], shuffled["losses"]) and declared["losses"].isfinite().all()
    for a, b in zip(declared["grad"].arrays, shuffled["grad"].arrays):
        assert torch.equal(a, b)


def _swap(kw, a, b):
    kw[a], kw[b] = kw[b], kw[a]


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@pytest.mark.parametrize("change,error,message", [
    (lambda kw: _swap(kw, "x", "action"), TypeError, "x must be float32, got torch.int64"),
    (lambda kw: _swap(kw, "reward", "weight"), ValueError, r"reward has shape \(3,\), expected \(3, 16\)"),
    (lambda kw: kw.update(x=kw["x"][:, :-1].contiguous()), ValueError, r"x has shape \(3, 15, 4\), expected \(3, 16, 4\)"),
    (lambda kw: kw.update(B=ROWS + 1), ValueError, r"x has shape \(3, 16, 4\), expected \(3, 17, 4\)"),
    (lambda kw: kw.update(x_next=kw["x_next"].transpose(0, 1)), ValueError, "x_next must be a contiguous CPU tensor"),
    (lambda kw: kw.update(online=kw["online"].arrays[:2]), ValueError, "online holds 2 arrays, expected 3"),
    (lambda kw: kw.update(online=[w.transpose(1, 2).contiguous() for w in kw["online"].arrays]), ValueError,
     r"online\[0\] has shape"),
    (lambda kw: kw.update(alpha=kw["beta"].arrays[:1]), ValueError, "alpha holds 1 arrays, expected 2"),
    (lambda kw: kw.update(gamma=1), TypeError, "gamma must be float, got int"),
    (lambda kw: kw.update(B=np.int64(ROWS)), TypeError, "B must be int, got int64"),
    (lambda kw: kw.update(hidden=2 ** 31), ValueError, "does not fit a 32-bit integer"),
    (lambda kw: kw.update(reward=kw["reward"].double()), TypeError, "reward must be float32, got torch.float64"),
    (lambda kw: kw.update(width=list(kw["width"])), TypeError, "width must be a tuple of ints, got list"),
    (lambda kw: kw.update(width=kw["width"][:-1]), ValueError, "width holds 3 numbers, expected 4"),
    (lambda kw: kw.update(losses=_read_only(np.full(3, np.nan, dtype=np.float32))), ValueError,
     "losses is written by the native code but is read-only"),
], ids=["swapped-x-action", "swapped-reward-weight", "fewer-rows", "wrong-B", "not-contiguous", "layer-missing",
        "transposed-weights", "membranes-missing", "int-gamma", "numpy-int", "int-overflow", "float64-reward",
        "list-width", "short-width", "read-only-output"])
def test_a_swapped_or_misshapen_argument_raises_before_the_kernel_runs(change, error, message):
    lib, kwargs = native_update.library(), td_arguments()
    change(kwargs)
    with pytest.raises(error, match=message):
        lib.snn_td_update(**kwargs)
    if isinstance(kwargs["losses"], torch.Tensor):
        assert untouched(kwargs)


def test_the_native_step_checks_its_arrays_and_its_member_rows_before_writing():
    pop = DQNPopulation(DQNSettings(episodes=2), MEMBERS)
    assert pop.backends.env_step.name == "native"
    step = NativeStep(pop)  # what the native backend binds at the population's first step
    before = pop.env.state.copy(), pop.replay.host_rows.copy(), pop.epsilon.copy()
    lib, M = native_update.library(), len(MEMBERS)
    outputs = dict(M=M, greedy=torch.zeros(M, dtype=torch.int64), spikes=torch.zeros(M, 2),
                   action=np.empty(M, dtype=np.int64), ended=np.empty(M, dtype=np.uint8))
    pop.streams.refill(np.arange(M))
    wrong_columns = {**step.fixed, "replay": np.zeros((M, pop.replay.capacity, 10), dtype=np.float32)}
    C = pop.replay.capacity
    with pytest.raises(ValueError, match=rf"replay has shape \(3, {C}, 10\), expected \(3, {C}, 11\)"):
        lib.cartpole_dqn_step(**wrong_columns, **outputs, rows=np.arange(M))
    with pytest.raises(ValueError, match=r"uv has shape \(3, 1024, 2\), expected \(2, 1024, 2\)"):
        lib.cartpole_dqn_step(**{**step.fixed, "P": M - 1}, **outputs, rows=np.arange(M))
    # a member row outside the population: refused by the kernel before it writes anything
    assert lib.cartpole_dqn_step(**step.fixed, **outputs, rows=np.array([0, 1, M])) == -1
    pop.streams.pos[1] = -1  # a draw position outside the member's block
    with pytest.raises(ValueError, match="outside the population or one with no draw left"):
        step(np.array([0, 1]), torch.zeros(2, dtype=torch.int64), torch.zeros(2, 2))
    after = pop.env.state, pop.replay.host_rows, pop.epsilon
    assert all(np.array_equal(a, b) for a, b in zip(before, after))
    assert (pop.replay.size == 0).all()


PROBE = """
extern "C" {
int probe_sum(int n, const double* x) { double s = 0; for (int i = 0; i < n; ++i) s += x[i]; return (int)s; }
double probe_last(int n, const double* const* xs) { return xs[n - 1][0]; }
}
"""


@pytest.fixture
def probe(tmp_path, monkeypatch):
    """A small library built through build.load into a private folder under tmp_path."""
    if not (shutil.which("g++") or shutil.which("c++")):
        pytest.skip("no C++ compiler")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    source = tmp_path / "probe.cpp"
    source.write_text(PROBE)
    return build.load([source], name="probe")


def test_a_library_without_a_declared_entry_point_is_unavailable(probe):
    with pytest.raises(build.NativeUnavailable, match=r"probe-\w+\.so has no entry point snn_td_update$"):
        boundary.Library(probe)


def test_a_new_entry_point_is_one_declaration(probe):
    """Declarations that Library does not bind by default (made with EntryPoint directly, so the
    training library's registry stays as it is)."""
    total = boundary.EntryPoint("probe_sum", boundary.INT, dict(n=boundary.INT, x=boundary.Array("float64", ("n",))))
    last = boundary.EntryPoint("probe_last", boundary.DOUBLE,
                               dict(n=boundary.INT, xs=boundary.Arrays("float64", "n", lambda d, i: (1,))))
    probe_sum, probe_last = total.bind(probe.probe_sum), last.bind(probe.probe_last)
    with pytest.raises(ValueError, match="plan, lambda cannot name"):  # the generated function's own names
        boundary.EntryPoint("probe_sum", None, {"plan": boundary.INT, "lambda": boundary.INT})
    assert probe_sum(n=3, x=np.array([1.0, 2.0, 4.0])) == 7
    with pytest.raises(ValueError, match=r"probe_sum: x has shape \(2,\), expected \(3,\)"):
        probe_sum(n=3, x=np.array([1.0, 2.0]))
    pointers = boundary.Pointers([np.array([1.0]), np.array([2.0])])
    assert probe_last(n=2, xs=pointers) == 2.0
    pointers.arrays[1] = np.array([5.0])  # an array that moved: its address is taken again
    assert probe_last(n=2, xs=pointers) == 5.0
    with pytest.raises(ValueError, match=r"xs\[0\] has shape \(2,\)"):
        probe_last(n=1, xs=[np.array([1.0, 2.0])])
