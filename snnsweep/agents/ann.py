"""A population of P ReLU multilayer perceptrons (ANN Q-networks, ANN actors, TD3 critics)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from snnsweep.snn.network import member_generators


class SavedOutputReLU(torch.autograd.Function):
    """max(x, 0) cast to `dtype` (the next layer's matmul dtype; None: x's own), whose backward keeps
    that output instead of a boolean mask.

    With torch.relu, the compiled training graph saves `out <= 0` as a bool tensor for the backward,
    and inductor's CPU kernels store bool tensors about 30x slower than float ones (docs/BENCHMARKS.md,
    TD3). Here the one saved tensor is the output, which the next layer's weight gradient needs
    anyway. The gradient is torch.relu's: g where the output is positive, else 0 (for finite g). (In
    bf16, a positive float32 below bf16's smallest subnormal, ~9e-41, rounds to 0 and passes no gradient.)
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, dtype: torch.dtype | None) -> torch.Tensor:  # type: ignore[override]
        out = torch.relu(x) if dtype is None else torch.relu(x).to(dtype)
        ctx.save_for_backward(out)
        ctx.in_dtype = x.dtype
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:  # type: ignore[override]
        (out,) = ctx.saved_tensors
        # sign(out) is 1 where out > 0, else 0; unlike a comparison, it gives the partitioner no bool
        # tensor to move into the forward and save (it did so where the output itself was not needed)
        return (grad * torch.sign(out)).to(ctx.in_dtype), None


def relu(x: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    return SavedOutputReLU.apply(x, dtype)


class PopulationMLP(nn.Module):
    """P MLPs of sizes [in, H1, ..., out] with biases; ReLU between layers, optional tanh output.

    Initialised as torch.nn.Linear is (uniform in +-1/sqrt(fan_in)), each member from its own seed.
    """

    def __init__(
        self,
        sizes: Sequence[int],
        seeds: Sequence[int],
        output_activation: str | None = None,
        matmul_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if output_activation not in (None, "tanh"):
            raise ValueError(f"unknown output activation {output_activation!r}")
        self.sizes = list(sizes)
        self.output_activation = output_activation
        self.matmul_dtype = matmul_dtype
        self.num_members = len(seeds)
        gens = member_generators(seeds)
        weights, biases = [], []
        for n_in, n_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / n_in**0.5
            w = torch.stack([(torch.rand(n_in, n_out, generator=g) * 2 - 1) * bound for g in gens])
            b = torch.stack([(torch.rand(1, n_out, generator=g) * 2 - 1) * bound for g in gens])
            weights.append(nn.Parameter(w))
            biases.append(nn.Parameter(b))
        self.weights = nn.ParameterList(weights)
        self.biases = nn.ParameterList(biases)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [P, B, in] -> [P, B, out]; x may hold fewer rows than P: then only the first x.shape[0]
        members are evaluated (TD3's actor loss needs only the first of each member's twin critics)."""
        last = len(self.weights) - 1
        rows = x.shape[0]
        for li, (w, b) in enumerate(zip(self.weights, self.biases)):
            if rows < self.num_members:
                w, b = w[:rows], b[:rows]
            if self.matmul_dtype is None:
                x = torch.baddbmm(b, x, w)
            else:
                x = torch.bmm(x.to(self.matmul_dtype), w.to(self.matmul_dtype)).to(b.dtype) + b
            if li < last:
                x = relu(x, self.matmul_dtype)  # bf16: already the next matmul's operand
        return torch.tanh(x) if self.output_activation == "tanh" else x
