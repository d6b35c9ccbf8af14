"""Every DQN backend against the reference (snnsweep.agents.dqn.algorithm), part by part: the same
greedy actions and spikes, losses and gradients, Adam steps, environment steps (replay contents,
returns, final weights), for spiking (both timings) and ReLU networks, in float32 and bfloat16.

A backend joins the suite by joining `backends.BACKENDS`; beside each backend by its name run the
torch backend's variants (chunked with the compiled update's padding; compiled, slow). Parts a
backend lists in `exact` must equal the reference bit for bit; the others to float rounding.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from snnsweep.agents.common import load_state_dict_bytes
from snnsweep.agents.dqn import algorithm
from snnsweep.agents.dqn.backends import BACKENDS, Backend, Backends, TorchBackend
from snnsweep.agents.dqn.population import DQNPopulation, WorkingSet
from snnsweep.agents.settings import DQNSettings
from snnsweep.snn import encode
from support.dqn_inputs import graded_members, random_batch, varied_members

GAMMA = 0.99
SPIKING = varied_members(4)
ANN = [algorithm.DQNMember(None, seed=i) for i in range(4)]
CPU = torch.device("cpu")

# what runs beside the backends by name: the torch backend chunked (2 members a call, the last chunk
# padded as the compiled update pads it) and compiled
VARIANTS: dict[str, Callable[[], Backend]] = {
    **BACKENDS,
    "torch-chunked": lambda: TorchBackend(chunk=3, pad=True),
    "torch-compiled": lambda: TorchBackend(compile_=True),
}
SLOW_VARIANTS = {"torch-compiled"}  # compiling costs 15-50 s a shape: one case per test


class Reference(Backend):
    """The algorithm module's functions, called as they are: what every backend is held to."""

    name = "reference"

    @classmethod
    def applies(cls, part, net, device, population):
        return True

    def act(self, work, x, record):
        return algorithm.greedy_actions(work.net, work.online(), x, record)

    def losses_and_gradients(self, work, batch):
        return algorithm.losses_and_gradients(work.net, work.params, work.buffers, work.target, batch,
                                              work.settings.gamma, work.settings.encoding)

    def env_step(self, pop, obs, greedy, counts):
        return algorithm.env_step(pop, obs, greedy, counts)


@dataclass(frozen=True)
class Case:
    network: str = "snn"
    dtype: str = "float32"
    timing: str = "reference"
    sim_time: int = 4
    encoding: str = "one-neuron"
    hidden: tuple[int, ...] = (32, 24)
    rows: int = 16  # batch rows per member

    def settings(self, **more) -> DQNSettings:
        return DQNSettings(network=self.network, matmul_dtype=self.dtype, timing=self.timing, sim_time=self.sim_time,
                           encoding=self.encoding, hidden=self.hidden, gamma=GAMMA, **more)

    @property
    def members(self):
        return SPIKING if self.network == "snn" else ANN

    @property
    def id(self) -> str:
        if self.network == "ann":
            return f"ann-{self.dtype}"
        return f"snn-{self.timing}-T{self.sim_time}-{self.encoding}-{'x'.join(map(str, self.hidden))}-b{self.rows}-{self.dtype}"


CORE = [Case(), Case(timing="chip"), Case(network="ann"), Case(dtype="bfloat16"), Case(network="ann", dtype="bfloat16"),
        Case(timing="chip", dtype="bfloat16")]
EDGES = [  # the native kernels' edge cases, in both timings
    *(dataclasses.replace(c, timing=t) for t in ("reference", "chip") for c in (
        Case(sim_time=2, rows=32),  # one update: chip timing's readout sees no spike
        Case(sim_time=3, encoding="two-neuron"),  # chip: the first layer gets no gradient
        Case(sim_time=5, hidden=(32, 48, 17), rows=13),  # three hidden layers, odd widths, a short row block
        Case(sim_time=10, encoding="two-neuron"),
        Case(hidden=(150, 24), rows=5),  # a layer wider than one pass of register accumulators
    )),
]


def inexact(part: str) -> list[str]:
    """The variants that compute `part` to float rounding only: the edge cases run for them."""
    return [name for name, make in VARIANTS.items() if part not in make().exact and name not in SLOW_VARIANTS]


def cases(pool: list[Case], variants=VARIANTS) -> list:
    """(variant, case) for every variant and case; a slow variant runs the first case only."""
    out = []
    for name in variants:
        for i, case in enumerate(pool):
            if name in SLOW_VARIANTS and i:
                continue
            marks = [pytest.mark.slow] if name in SLOW_VARIANTS else []
            out.append(pytest.param(name, case, id=f"{name}-{case.id}", marks=marks))
    return out


def backend_or_skip(name: str, part: str, net, population=None) -> Backend:
    backend = VARIANTS[name]()
    if not backend.applies(part, net, CPU, population):
        pytest.skip(f"{name} does not compute {part} for this network (choose_backends picks torch there)")
    return backend


def working_set(case: Case, backend: Backend, **more) -> WorkingSet:
    settings = case.settings(**more)
    net = algorithm.build_q_network(settings, case.members)
    return WorkingSet(net, settings, CPU, Backends(backend, backend))


def observations(case: Case, k: int) -> torch.Tensor:
    return encode(torch.randn(len(case.members), 1, 4, generator=torch.Generator().manual_seed(k)) * 2, case.encoding)


@pytest.mark.parametrize("name,case", cases(CORE) + cases(EDGES[:2] + EDGES[5:7], inexact("action_selection")))
def test_action_selection_matches_the_reference(name, case):
    """Greedy actions and spike counts of every member over many observations; where a backend is not
    exact, actions may differ only where the two Q-values are closer than float rounding."""
    probe = algorithm.build_q_network(case.settings(), case.members)
    backend = backend_or_skip(name, "action_selection", probe)
    work = working_set(case, backend)
    record = "counts" if case.network == "snn" else None
    exact = "action_selection" in backend.exact
    compared = 0
    for k in range(12):
        x = observations(case, k)
        actions, spikes = work.act(x, record)
        ref_actions, ref_spikes = algorithm.greedy_actions(work.net, work.online(), x, record)
        assert (spikes is None) == (ref_spikes is None)
        if spikes is not None:
            assert torch.equal(spikes, ref_spikes)
        q, _ = algorithm.q_forward(work.net, work.online(), x)
        clear = (q[:, 0, 0] - q[:, 0, 1]).abs() > 1e-4
        if exact:
            assert torch.equal(actions, ref_actions)
        else:
            assert torch.equal(actions[clear], ref_actions[clear])
        compared += int(clear.sum())
    if case.timing == "chip" and case.sim_time <= len(case.hidden) + 1:
        # the readout is len(hidden) + 1 updates of delay from the input: it sees no spike, every
        # Q-value is 0 and both take action 0
        assert compared == 0 and torch.equal(actions, torch.zeros_like(actions))
    else:
        assert compared > 20  # the comparison covered real decisions


def float64_reference(work: WorkingSet, batch):
    """The reference's losses and gradients in float64 (the rounding-free answer a float32 backend approximates)."""
    d = torch.float64
    params = {n: p.detach().to(d) for n, p in work.params.items()}
    buffers = {n: b.to(d) for n, b in work.buffers.items()}
    target = {n: t.to(d) for n, t in work.target.items()}
    part = {k: v.to(d) if v.is_floating_point() else v for k, v in batch.items()}
    return algorithm.losses_and_gradients(work.net, params, buffers, target, part, GAMMA, work.settings.encoding)


@pytest.mark.parametrize("name,case", cases(CORE) + cases(EDGES, inexact("update")))
def test_losses_and_gradients_match_the_reference(name, case):
    """Bit for bit where the backend is exact; else, against float64, an error of the reference's own
    float32 size (at most 10x it, and 1e-4 of the gradient's scale)."""
    probe = algorithm.build_q_network(case.settings(), case.members)
    backend = backend_or_skip(name, "update", probe)
    work = working_set(case, backend)
    with torch.no_grad():
        for t in work.target.values():  # a target apart from the online weights
            t.mul_(1.1)
    batch = random_batch(len(case.members), seed=case.sim_time, batch=case.rows)
    losses, grads = work.backends.update.losses_and_gradients(work, batch)
    ref_losses, ref_grads = algorithm.losses_and_gradients(work.net, work.params, work.buffers, work.target, batch,
                                                           GAMMA, case.encoding)
    assert losses.shape == (len(case.members),) and losses.min() > 0 and grads.keys() >= {"weights.0"}
    assert set(grads) == set(ref_grads)
    if "update" in backend.exact:
        assert torch.equal(losses, ref_losses)
        for n, g in grads.items():
            assert torch.equal(g, ref_grads[n]), n
        return
    exact_losses, exact_grads = float64_reference(work, batch)
    torch.testing.assert_close(losses.double(), exact_losses, rtol=1e-5, atol=1e-6)
    for n, g in grads.items():
        scale = exact_grads[n].abs().max().item()
        error = (g.double() - exact_grads[n]).abs().max().item()
        reference_error = (ref_grads[n].double() - exact_grads[n]).abs().max().item()
        if scale == 0:  # chip timing at T = 2 or 3: this layer's weights get no gradient at all
            assert error == 0 and reference_error == 0, n
            continue
        assert error <= max(10 * reference_error, 1e-6 * scale), (n, error, reference_error, scale)
        assert error <= 1e-4 * scale, (n, error, scale)


@pytest.mark.parametrize("name,case", cases(CORE))
def test_adam_steps_follow_the_reference(name, case):
    """Three updates, three members leaving (`keep`: the backend follows the new rows), two more updates."""
    backend = backend_or_skip(name, "update", algorithm.build_q_network(case.settings(), case.members))
    work, ref = working_set(case, backend, batch_size=16), working_set(case, Reference(), batch_size=16)
    initial = {n: p.detach().clone() for n, p in ref.params.items()}
    for k in range(5):
        if k == 3:
            for w in (work, ref):
                w.keep(np.array([3, 1]))
        batch = random_batch(work.rows.size, seed=k, batch=16)
        assert work.update(batch).all() and ref.update(batch).all()
    assert work.rows.tolist() == ref.rows.tolist() == [3, 1]
    moved = max((ref.params[n] - initial[n][[3, 1]]).abs().max().item() for n in ref.params)
    assert moved > 1e-3  # five Adam steps of lr 1e-3 really moved the weights
    for n, p in work.params.items():
        if "update" in backend.exact:
            assert torch.equal(p, ref.params[n]), n
            for key in ("exp_avg", "exp_avg_sq"):
                assert torch.equal(work.optimizer.state[p][key], ref.optimizer.state[ref.params[n]][key]), (n, key)
        else:
            torch.testing.assert_close(p, ref.params[n], rtol=0, atol=2e-5)


STEP_CASES = [
    (Case(), {}, None),
    # the published code's episode ends and starts, the two-neuron encoding, the chip's timing, v1's limit
    (Case(encoding="two-neuron", timing="chip", sim_time=5),
     dict(truncation_as_terminal=True, fixed_start=True, env_id="CartPole-v1"), 15),
    (Case(network="ann"), {}, None),
    (Case(dtype="bfloat16"), {}, None),
]


def train(case: Case, settings: DQNSettings, time_limit: int | None, backend: Backend | None) -> DQNPopulation:
    """A population trained with `backend` for every part it applies to and computes exactly
    (`exact`; all of its parts with `exact=False`), the reference for the rest (None: all of them)."""
    pop = DQNPopulation(settings, case.members[:3])
    if time_limit:  # episodes that reach the limit while the members still play badly
        pop.env.max_steps = time_limit
    reference = Reference()
    chosen = {p: backend if backend is not None and p in backend.exact and backend.applies(p, pop.work.net, CPU, pop)
              else reference for p in ("action_selection", "update", "env_step")}
    pop.backends = pop.work.backends = Backends(**chosen)
    while pop.training:
        pop.step()
    return pop


@pytest.mark.parametrize("name", [n for n in VARIANTS if n not in SLOW_VARIANTS])  # compiled: below
@pytest.mark.parametrize("case,more,time_limit", STEP_CASES, ids=["snn", "published-resets-chip-limit", "ann", "bf16"])
def test_training_on_the_exact_parts_matches_the_reference(name, case, more, time_limit):
    """A short training with the backend computing the parts it computes exactly (the reference the
    rest): the same replay contents, returns, counters and final weights, bit for bit, while members
    leave at different steps."""
    settings = case.settings(episodes=8, batch_size=16, compile=False, **more)
    backend = VARIANTS[name]()
    got, ref = train(case, settings, time_limit, backend), train(case, settings, time_limit, None)
    assert min(ref.updates) > 20 and len({r.env_steps for r in ref.results}) > 1  # learned; left at different steps
    assert got.returns == ref.returns
    assert torch.equal(got.replay.data, ref.replay.data)
    for field in ("epsilon", "episode_return", "spike_totals", "obs", "updates"):
        np.testing.assert_array_equal(getattr(got, field), getattr(ref, field), err_msg=field)
    np.testing.assert_array_equal(got.env.state, ref.env.state)
    np.testing.assert_array_equal(got.env.elapsed, ref.env.elapsed)
    np.testing.assert_array_equal(got.replay.position, ref.replay.position)
    for a, b in zip(got.results, ref.results, strict=True):
        assert a.status == b.status == "completed" and a.env_steps == b.env_steps
        assert a.firing_rates == b.firing_rates
        final, reference = load_state_dict_bytes(a.checkpoint), load_state_dict_bytes(b.checkpoint)
        assert final.keys() == reference.keys() and all(torch.equal(final[k], reference[k]) for k in final)
    if case.network == "snn":
        assert ref.spike_totals.sum() > 0
    if time_limit:  # transitions stored as terminal at the time limit, as the published code stores them
        lengths = np.concatenate([np.asarray(r) for r in ref.returns])
        assert (lengths == time_limit).sum() > 5 and ref.replay.terminated.sum() > (lengths < time_limit).sum()


@pytest.mark.slow
def test_compiled_training_follows_the_reference():
    """The compiled torch backend for every part (chunks of 2, padded): the same episodes as the
    eager reference over 25 episodes, although its fused kernels round differently."""
    settings = DQNSettings(episodes=25, sim_time=3, batch_size=32, member_chunk=2, native_update=False, compile=True)
    members = graded_members(3)
    compiled = DQNPopulation(settings, members)
    while compiled.training:
        compiled.step()
    reference = DQNPopulation(dataclasses.replace(settings, compile=False), members)
    reference.backends = reference.work.backends = Backends(Reference(), Reference(), Reference())
    while reference.training:
        reference.step()
    assert compiled.work.compiled and all(r.extra["compiled"] for r in compiled.results)  # no fallback
    for e, c in zip(reference.results, compiled.results, strict=True):
        assert e.extra["updates"] > 50
        np.testing.assert_allclose(c.episode_returns, e.episode_returns)
        assert c.env_steps == e.env_steps


# bfloat16 keeps 8 significant bits: one rounding is at most 2^-9 (0.2 %) relative. Its Q-values
# against float32 on the same master weights:
# - ReLU network: each of the three layers rounds its input and its weights and adds one rounding of
#   its float32-accumulated product, nine roundings in all, well under 2^-5 (3 %) of the Q scale
#   (measured: 0.3 %). The loss, a square of a difference of such numbers, within 2^-5 relative
#   (measured 0.1 %), and every member's gradient points the same way (cosine >= 0.98; measured 0.99;
#   single entries may differ more where a ReLU's input changes sign).
# - Spiking network: a current rounded by 0.2 % crosses the threshold differently now and then, and a
#   flipped spike changes the Q-values by a whole weight row (measured: up to 18 % of the Q scale in
#   5-7 % of the samples). Where every hidden spike agrees, the Q-values differ by the readout
#   weights' rounding alone: within 2^-7 (0.8 %) of the Q scale (measured 0.22 %). The spike trains
#   must agree in at least 85 % of the samples (measured 93-95 %).
BF16_Q_ANN, BF16_Q_SPIKING, BF16_LOSS_ANN, BF16_COSINE_ANN, BF16_SPIKES_AGREE = 2**-5, 2**-7, 2**-5, 0.98, 0.85


@pytest.mark.parametrize("name", list(BACKENDS))
@pytest.mark.parametrize("case", [Case(dtype="bfloat16"), Case(dtype="bfloat16", timing="chip"),
                                  Case(network="ann", dtype="bfloat16")], ids=lambda c: c.id)
def test_bfloat16_stays_within_its_rounding_of_the_float32_reference(name, case):
    bf16_net = algorithm.build_q_network(case.settings(), case.members)
    backend = backend_or_skip(name, "update", bf16_net)
    work = working_set(case, backend)
    fp32_net = algorithm.build_q_network(dataclasses.replace(case.settings(), matmul_dtype="float32"), case.members)
    tensors = work.online()
    batch = random_batch(len(case.members), seed=0, batch=128)
    x = encode(batch["obs"], case.encoding)
    record = "raster" if case.network == "snn" else None
    q16, r16 = algorithm.q_forward(work.net, tensors, x, record)
    q32, r32 = algorithm.q_forward(fp32_net, tensors, x, record)
    scale = q32.abs().max()
    error = (q16 - q32).abs().amax(dim=-1) / scale  # [M, B]
    if case.network == "ann":
        assert error.max() <= BF16_Q_ANN
        losses, grads = backend.losses_and_gradients(work, batch)
        ref = WorkingSet(fp32_net, dataclasses.replace(case.settings(), matmul_dtype="float32"), CPU,
                         Backends(Reference(), Reference()))
        ref_losses, ref_grads = ref.backends.update.losses_and_gradients(ref, batch)
        assert ((losses - ref_losses).abs() / ref_losses).max() <= BF16_LOSS_ANN
        for n, g in grads.items():
            cosine = torch.nn.functional.cosine_similarity(g.flatten(1), ref_grads[n].flatten(1), dim=1)
            assert cosine.min() >= BF16_COSINE_ANN, (n, cosine)
        return
    agree = torch.ones(error.shape, dtype=torch.bool)
    for a, b in zip(r16.raster, r32.raster):  # [T - 1, M, B, N] per hidden layer
        agree &= (a == b).all(dim=0).all(dim=-1)
    assert agree.float().mean() >= BF16_SPIKES_AGREE
    assert (~agree).any()  # the flips the tolerance is about do happen: the test sees both kinds
    assert error[agree].max() <= BF16_Q_SPIKING
