"""The DQN update two ways: autograd through the step-by-step LIF loop, and hand-written BPTT.

The training path (`snnsweep.agents.dqn.td_losses` + `backward()`, compiled) simulates the network
update by update: every update runs the layer's matmul on one [C, B, H] slice and then its LIF
step, and autograd saves what the backward needs. The alternative measured here is a fused
time loop: each layer's whole time loop at once (in the reference timing a layer's
spikes do not depend on the layers after it), so every weight product covers all T - 1 updates in
one [C, (T-1) B, H] matmul, each layer's LIF recurrence is one pointwise chain that inductor fuses
into one kernel, and the backward is written by hand (no autograd graph at all): the reverse
recurrence of the LIF state with the SuperSpike surrogate, as `snnsweep.snn.neurons` defines it.

It first checks that both give the same losses and weight gradients (float tolerance) in both
timings, then times one P = 121 update (C members per call, as `DQNSettings.member_chunk`)
alternately, so both see the same machine state, each configuration in a fresh process (in one
process the graphs of earlier shapes turn later ones dynamic and the allocator's state carries
over: both moved the timings by 20-30%). Per CPU second of that process, one thread.

    .venv/bin/python benchmarks/bench_bptt.py
    .venv/bin/python benchmarks/bench_bptt.py --times 10 --chunks 4,16 --bf16
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import torch

from snnsweep.agents.dqn import td_losses
from snnsweep.snn import SURROGATE_SCALE, Membrane, SpikingNetwork, encode
from snnsweep.snn.neurons import readout_gains

BATCH, HIDDEN, GAMMA, POPULATION = 128, (64, 64), 0.99, 121


def product(x: torch.Tensor, w: torch.Tensor, dtype: torch.dtype | None) -> torch.Tensor:
    return torch.bmm(x, w) if dtype is None else torch.bmm(x.to(dtype), w.to(dtype)).float()


def delayed(s: torch.Tensor, chip: bool) -> torch.Tensor:
    """[C, U, B, H] spike trains as the next layer sees them: one update late in the chip's timing."""
    return torch.cat([torch.zeros_like(s[:, :1]), s[:, :-1]], 1) if chip else s


def layer_forward(x, weights, membranes, ra, rb, updates, chip, dtype):
    """Readout membrane [C, B, out], and per hidden layer (its input trains [C, U*B, H], its LIF margins [C, U, B, H])."""
    C, B = x.shape[0], x.shape[1]
    saved, source = [], None
    for li, (a, b, th) in enumerate(membranes):
        if li == 0:  # the observation is a constant current
            current = product(x, weights[0], dtype)
        else:
            current = product(source, weights[li], dtype).view(C, updates, B, -1)
        syn = mem = torch.zeros(C, B, current.shape[-1])
        margins, spikes = [], []
        for t in range(updates):
            syn = current if li == 0 else a * syn + current[:, t]
            mem = b * mem + syn
            over = mem - th
            margins.append(over)
            spikes.append((over > 0).to(x.dtype))
            mem = mem.masked_fill(over > 0, 0.0)
        source = delayed(torch.stack(spikes, 1), chip).reshape(C, updates * B, -1)
        saved.append((source, torch.stack(margins, 1)))
    current = product(source, weights[-1], dtype).view(C, updates, B, -1)
    return sum(g * current[:, t] for t, g in enumerate(readout_gains(ra, rb, updates))), saved


def handwritten_update(x, x_next, action, reward, terminated, weight, weights, target, membranes, ra, rb,
                       sim_time: int, chip: bool, dtype):
    """(per-member TD losses [C], d(sum weight * loss)/dW per weight matrix), without autograd."""
    U, (C, B) = sim_time - 1, x.shape[:2]
    q_next, _ = layer_forward(x_next, target, membranes, ra, rb, U, chip, dtype)
    y = reward + GAMMA * q_next.max(dim=-1).values * (1.0 - terminated)
    q, saved = layer_forward(x, weights, membranes, ra, rb, U, chip, dtype)
    err = q.gather(-1, action.unsqueeze(-1)).squeeze(-1) - y
    g_q = torch.zeros_like(q).scatter(-1, action.unsqueeze(-1), ((2.0 / B) * err * weight.view(-1, 1)).unsqueeze(-1))
    per_update = [g * g_q for g in readout_gains(ra, rb, U)]  # the readout is linear: each update's gain
    g_current = torch.stack(per_update, 1).view(C, U * B, -1)
    grads = [None] * len(weights)
    for li in reversed(range(len(membranes))):
        source, margins = saved[li]
        grads[li + 1] = product(source.transpose(1, 2), g_current, dtype)
        g_source = product(g_current, weights[li + 1].transpose(1, 2), dtype).view(C, U, B, -1)
        g_spikes = torch.cat([g_source[:, 1:], torch.zeros_like(g_source[:, :1])], 1) if chip else g_source
        a, b, _ = membranes[li]
        g_mem = g_syn = torch.zeros_like(g_spikes[:, 0])
        for t in reversed(range(U)):
            over = margins[:, t]
            # reset: no gradient through a reset membrane; spike: SuperSpike's surrogate
            g_pre = torch.where(over > 0, 0.0, g_mem) + g_spikes[:, t] / (SURROGATE_SCALE * over.abs() + 1.0) ** 2
            g_syn = g_pre if li == 0 else g_pre + a * g_syn
            per_update[t] = g_syn
            g_mem = b * g_pre
        if li == 0:
            grads[0] = product(x.transpose(1, 2), torch.stack(per_update).sum(0), dtype)
        else:
            g_current = torch.stack(per_update, 1).view(C, U * B, -1)
    return err.pow(2).mean(dim=1), grads


def problem(members: int, sim_time: int, timing: str, encoding: str, dtype):
    mems = [Membrane(alpha=0.1 + 0.08 * (i % 11), beta=0.1 + 0.07 * (i % 13), threshold=0.2 + 0.05 * (i % 7),
                     sigma=0.1 * (i % 2)) for i in range(members)]
    obs = 4 * (2 if encoding == "two-neuron" else 1)
    net = SpikingNetwork([obs, *HIDDEN, 2], mems, list(range(members)), sim_time, timing, matmul_dtype=dtype)
    params = {n: p.detach().clone().requires_grad_(True) for n, p in net.named_parameters()}
    buffers = {n: b.clone() for n, b in net.named_buffers()}
    target = {n: p.detach() * 1.1 for n, p in params.items()}
    batch = {"obs": torch.randn(members, BATCH, 4), "next_obs": torch.randn(members, BATCH, 4),
             "action": torch.randint(0, 2, (members, BATCH)), "reward": torch.ones(members, BATCH),
             "terminated": (torch.rand(members, BATCH) < 0.1).float()}
    return net, params, buffers, target, batch, encoding


def run_autograd(fn, net, params, buffers, target, batch, encoding, weight):
    for p in params.values():
        p.grad = None
    losses = fn(net, {**params, **buffers}, {**target, **buffers}, batch, GAMMA, encoding)
    (losses * weight).sum().backward()
    return losses.detach(), [params[f"weights.{i}"].grad for i in range(len(net.weights))]


def run_handwritten(fn, net, params, buffers, target, batch, encoding, weight):
    n = len(net.weights)
    membranes = [net_membrane(buffers, li) for li in range(n - 1)]
    return fn(encode(batch["obs"], encoding), encode(batch["next_obs"], encoding), batch["action"], batch["reward"],
              batch["terminated"], weight, [params[f"weights.{i}"].detach() for i in range(n)],
              [target[f"weights.{i}"] for i in range(n)], membranes, buffers["readout_alpha"],
              buffers["readout_beta"], net.sim_time, net.timing == "chip", net.matmul_dtype)


def net_membrane(buffers, layer: int):
    return buffers[f"alpha_{layer}"], buffers[f"beta_{layer}"], buffers[f"theta_{layer}"]


def check() -> float:
    """Largest relative gradient difference over both timings, T = 3 / 5 / 10 and both encodings (eager)."""
    worst = 0.0
    for timing in ("reference", "chip"):
        for T in (3, 5, 10):
            for encoding in ("one-neuron", "two-neuron"):
                prob = problem(6, T, timing, encoding, None)
                weight = torch.tensor([1.0, 1, 0, 1, 1, 1])  # a padded row: weight 0
                l1, g1 = run_autograd(td_losses, *prob, weight)
                with torch.no_grad():
                    l2, g2 = run_handwritten(handwritten_update, *prob, weight)
                assert torch.allclose(l1, l2, rtol=1e-5, atol=1e-6), (timing, T, encoding)
                for a, b in zip(g1, g2):
                    a = torch.zeros_like(b) if a is None else a  # None: no gradient reaches it (chip, T = 3)
                    worst = max(worst, ((a - b).abs().max() / b.abs().max().clamp(min=1e-30)).item())
    return worst


def time_update(chunk: int, sim_time: int, dtype, reps: int) -> dict:
    prob = problem(chunk, sim_time, "reference", "one-neuron", dtype)
    weight = torch.ones(chunk)
    calls = -(-POPULATION // chunk)
    compiled_autograd, compiled_handwritten = torch.compile(td_losses), torch.compile(handwritten_update)

    def autograd_once():
        run_autograd(compiled_autograd, *prob, weight)

    def handwritten_once():
        with torch.no_grad():
            run_handwritten(compiled_handwritten, *prob, weight)

    designs = {"autograd": autograd_once, "handwritten": handwritten_once}
    times: dict[str, list[float]] = {k: [] for k in designs}
    for f in designs.values():  # compile and warm
        f(), f()
    for _ in range(reps):  # alternate, so both see the same machine state
        for name, f in designs.items():
            t = time.process_time()
            for _ in range(calls):
                f()
            times[name].append(time.process_time() - t)
    med = {k: sorted(v)[len(v) // 2] * 1e3 for k, v in times.items()}
    return {"chunk": chunk, "sim_time": sim_time, "dtype": str(dtype or torch.float32),
            "autograd_ms": med["autograd"], "handwritten_ms": med["handwritten"],
            "speedup": med["autograd"] / med["handwritten"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--times", default="3,10", help="simulation times, comma-separated")
    ap.add_argument("--chunks", default="4,16", help="members per update call, comma-separated")
    ap.add_argument("--bf16", action="store_true", help="also time with bf16 matmuls")
    ap.add_argument("--reps", type=int, default=7, help="timed P = 121 updates per design (median reported)")
    ap.add_argument("--json", help="also write the results to this file")
    ap.add_argument("--one", nargs=3, metavar=("T", "C", "DTYPE"), help=argparse.SUPPRESS)  # one timing, JSON out
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    if args.one:
        T, C, dt = args.one
        print(json.dumps(time_update(int(C), int(T), torch.bfloat16 if dt == "bf16" else None, args.reps)))
        return
    worst = check()
    print(f"hand-written gradients against autograd: largest relative difference {worst:.1e}", flush=True)
    rows = []
    for dt in ("fp32", "bf16") if args.bf16 else ("fp32",):
        for T in args.times.split(","):
            for C in args.chunks.split(","):
                out = subprocess.run([sys.executable, __file__, "--one", T, C, dt, "--reps", str(args.reps)],
                                     check=True, capture_output=True, text=True).stdout
                r = json.loads(out.strip().splitlines()[-1])
                rows.append(r)
                print(f"P={POPULATION} T={r['sim_time']:2d} C={r['chunk']:3d} {r['dtype']:14s} autograd {r['autograd_ms']:6.1f} ms  "
                      f"hand-written {r['handwritten_ms']:6.1f} ms  ({r['speedup']:.2f}x)", flush=True)
    machine = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "torch": torch.__version__,
               "threads": 1, "loadavg_end": os.getloadavg()}
    print(json.dumps(machine))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"machine": machine, "max_rel_grad_diff": worst, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
