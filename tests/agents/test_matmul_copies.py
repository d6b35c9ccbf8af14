"""bf16 weight copies kept between updates (TD3) and the ReLU that saves its output: same arithmetic as before."""
import pytest
import torch

from snnsweep.agents.ann import relu
from snnsweep.agents.td3 import TD3Member, TD3Population, TD3Settings


def test_relu_has_torch_relus_values_and_gradient_in_both_dtypes():
    x = torch.tensor([-2.0, -1e-30, 0.0, 1e-30, 0.5, 3.0]).repeat(4, 1) * torch.randn(4, 1).sign()
    g = torch.randn(4, 6)
    for dtype in (None, torch.bfloat16):
        a, b = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
        ours = relu(a, dtype)
        ref = torch.relu(b) if dtype is None else torch.relu(b).to(dtype)
        assert ours.dtype == ref.dtype and torch.equal(ours, ref)
        ours.backward(g.to(ours.dtype))
        ref.backward(g.to(ref.dtype))
        assert a.grad.dtype == torch.float32 and torch.equal(a.grad, b.grad)
        assert a.grad[x <= 0].abs().sum() == 0 and a.grad[x > 0].abs().sum() > 0


def _train(copies: bool, native: bool, steps: int = 90):
    settings = TD3Settings(env="pendulum", steps=200, warmup_steps=40, eval_every=0, replay_size=200,
                           hidden=(32, 24), batch_size=16, matmul_dtype="bfloat16", compile=False, native_actor=native)
    pop = TD3Population(settings, [TD3Member("ann", None, 0), TD3Member("snn-uniform", None, 1),
                                   TD3Member("snn-random", None, 2)])
    if not copies:  # every forward casts the float32 masters itself, as before the copies existed
        for c in (pop.actor_w, pop.actor_target_w, pop.critics_w, pop.critics_target_w):
            c.tensors = {}
    losses = []
    for _ in range(steps):
        pop.step()
        losses.append(torch.cat([pop.last_critic_loss, pop.last_actor_loss]))
    return pop, torch.stack(losses[41:])


@pytest.mark.parametrize("native", [False, True], ids=["torch-actor", "native-actor"])
def test_td3_bf16_copies_train_exactly_as_casting_in_every_forward(native):
    with_copies, l1 = _train(copies=True, native=native)
    without, l2 = _train(copies=False, native=native)
    assert (with_copies.native is not None) == native
    assert with_copies.critic_updates == 50 and torch.isfinite(l1).all()
    assert torch.equal(l1, l2)
    for a, b in ((with_copies.actor, without.actor), (with_copies.critics, without.critics),
                 (with_copies.actor_target, without.actor_target), (with_copies.critics_target, without.critics_target)):
        for (name, p), q in zip(a.named_parameters(), b.parameters()):
            assert torch.equal(p, q), name
    # the copies are bf16 and up to date with their masters (the optimiser and the target updates refreshed them)
    for c in (with_copies.actor_w, with_copies.actor_target_w, with_copies.critics_w, with_copies.critics_target_w):
        assert c.tensors and all(t.dtype == torch.bfloat16 for t in c.tensors.values())
        for n, t in c.tensors.items():
            assert torch.equal(t, c.masters[n].detach().to(torch.bfloat16)), n
    with_copies.close()
    without.close()


@pytest.mark.parametrize("native", [True, False])
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_float32_keeps_no_copies_and_bf16_copies_only_weight_matrices(dtype, native):
    """bf16 copies are made of the matrices multiplied in bf16: the critics', and the spiking actor's only on the
    torch path (the native actor multiplies its float32 weights itself)."""
    pop = TD3Population(TD3Settings(env="pendulum", steps=50, warmup_steps=10, eval_every=0, replay_size=50,
                                    hidden=(8, 8), matmul_dtype=dtype, compile=False, native_actor=native),
                        [TD3Member("snn-uniform", None, 0)])
    names = set(pop.actor_w.tensors) | set(pop.critics_w.tensors)
    if dtype == "float32":
        assert names == set()
    elif native:
        assert names == {"weights.0", "weights.1", "weights.2"} and pop.native is not None
    else:
        assert names == {"snn.weights.0", "snn.weights.1", "snn.weights.2", "weights.0", "weights.1", "weights.2"}
    pop.close()
