"""Low-precision copies of a network's weight matrices, kept between updates (bf16 matmuls).

A network with a matmul dtype casts every weight matrix inside every forward: a full pass over
the matrix each time, and in training autograd also keeps the cast for the backward. TD3 runs
three to five forwards per step over the same 400 x 300 matrices. With copies, each matrix is cast
once per change of its float32 master instead, and the forwards take the copies
(`torch.func.functional_call`). The network's own cast (`w.to(dtype)`) is then a no-op.

The arithmetic is unchanged. A copy holds `master.to(dtype)`, which is what the forward's cast
would compute. The gradient that reaches the copy is the one the cast would pass back, and it goes
to the master in the master's dtype, where the optimizer keeps its float32 state. Biases and
membrane buffers are not matmul operands and stay float32.
"""
from __future__ import annotations

import torch
from torch import nn


def is_matmul_weight(name: str) -> bool:
    """`weights.<i>` of a PopulationMLP or SpikingNetwork, at any depth (`snn.weights.0`)."""
    return name.startswith("weights.") or ".weights." in name


def _owner(module: nn.Module, name: str) -> nn.Module:
    """The network that holds the weight `name` (`snn.weights.0` -> module.snn; `weights.0` -> module)."""
    prefix = name.rpartition("weights.")[0].rstrip(".")
    return module.get_submodule(prefix) if prefix else module


class MatmulCopies:
    """The weight matrices of `module` in `dtype`, for `functional_call`; no copies when dtype is None.

    `tensors` is what a forward passes to `functional_call(module, tensors, ...)`: empty without a
    matmul dtype, so the module's own float32 parameters are used and take the gradients.
    With `trainable`, the copies are autograd leaves. After a backward, `grads_to_masters` moves their
    gradients to the masters. After every change of the masters (optimizer step, target update),
    `refresh` recasts them.
    """

    def __init__(self, module: nn.Module, dtype: torch.dtype | None, trainable: bool) -> None:
        # only the matrices of networks that multiply in dtype: a float32 part (the native spiking actor
        # beside bf16 ANN actors) keeps its own weights
        self.masters = {n: p for n, p in module.named_parameters()
                        if is_matmul_weight(n) and getattr(_owner(module, n), "matmul_dtype", dtype) is not None}
        self.tensors: dict[str, torch.Tensor] = {}
        if dtype is not None:
            self.tensors = {n: p.detach().to(dtype).requires_grad_(trainable) for n, p in self.masters.items()}

    def detached(self) -> dict[str, torch.Tensor]:
        """The copies as constants (a loss that must not send gradients to this network)."""
        return {n: t.detach() for n, t in self.tensors.items()}

    def grads_to_masters(self) -> None:
        for n, t in self.tensors.items():
            if t.grad is not None:
                master = self.masters[n]
                master.grad = t.grad.to(master.dtype)
                t.grad = None

    def refresh(self) -> None:
        with torch.no_grad():
            for n, t in self.tensors.items():
                t.copy_(self.masters[n])
