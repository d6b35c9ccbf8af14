"""Emulator throughput: emulated inferences per second (batched episodes) vs the float model's.

One inference = one observation through the whole network: T-1 = 4 updates at T = 5 (the
paper's TD3 T; DQN CartPole at T = 5 for comparison). Emulated: the first-layer bias from the
weighted observation (13-bit mantissa + exponent) plus the integer engine in chip timing. Float:
`SpikingNetwork.forward` (P = 1, fp32) in chip timing, no grad. Both on the same CPU, same batch,
with one torch thread (what `score_checkpoint` uses) and, for the float model, also with the
default thread count; the engine also with `compile=True` (torch.compile fuses each LIF update;
the first call compiles, outside the timed blocks). The median of several repeats is reported, because a shared machine's
rates vary from block to block.

    .venv/bin/python benchmarks/bench_emulator.py [--quick] [--device cuda]

`--population` instead times what a sweep worker pays after training: scoring one population,
batched (`score_members`) against one member at a time (`score_checkpoint`, on a sample of the
members, scaled by emulated inferences): CartPole P = 121 at 10 episodes (hand-made spiking
controllers, one per membrane of the paper's 11 x 11 plane, so that episodes last up to 200 steps
as a trained model's do) and a TD3 Pendulum population of 10 400/300 actors (random weights: a
Pendulum episode always lasts 200 steps). Wall and CPU seconds (one torch thread: on a shared
machine the CPU seconds are what an idle core would take), with the load average.

    .venv/bin/python benchmarks/bench_emulator.py --population [--sim-time 10] [--sample 12]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import torch

from snnsweep.emulator.convert import convert, observation_bias
from snnsweep.emulator.engine import ChipEngine
from snnsweep.snn import Membrane, SpikingNetwork

NETWORKS = {  # name: (sizes, readout)
    "DQN CartPole 8-64-64-2": ([8, 64, 64, 2], "leaky"),
    "TD3 Hopper actor 22-400-300-3": ([22, 400, 300, 3], "integrate"),
}
SIM_TIME = 5


def rate(fn, batch: int, min_time: float, repeats: int) -> tuple[float, float]:
    """Median inferences per wall second and per CPU second of this process, over `repeats` timed
    blocks of >= min_time seconds. With one thread, the CPU-second rate is what an idle core gives."""
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        n, start, start_cpu = 0, time.perf_counter(), time.process_time()
        while True:
            fn()
            n += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_time:
                break
        wall.append(n * batch / elapsed)
        cpu.append(n * batch / max(time.process_time() - start_cpu, 1e-9))
    return statistics.median(wall), statistics.median(cpu)


def balancing_member(alpha: float, theta: float, sim_time: int, seed: int) -> dict[str, torch.Tensor]:
    """A trained member without the training: route the linear CartPole controller 'push right
    when 0.1 x + 0.5 v + 10 angle + 2 angular velocity > 0' through the spiking layers instead
    (two opposed groups of 32 neurons per layer, 10% weight noise per member)."""
    net = SpikingNetwork([4, 64, 64, 2], [Membrane(alpha, alpha, theta)], [seed], sim_time, "reference", "leaky")
    gain = torch.tensor([0.1, 0.5, 10.0, 2.0])
    sign = torch.cat([torch.ones(32), -torch.ones(32)])
    layers = [20 * gain[:, None] * sign, torch.block_diag(*[torch.full((32, 32), 1 / 8)] * 2),
              0.1 * torch.stack([sign < 0, sign > 0], dim=1).float()]
    noise = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for w, base in zip(net.weights, layers):
            w.copy_((base * (1 + 0.1 * torch.randn(base.shape, generator=noise)))[None])
    return net.state_dict()


def time_population(label: str, states: list, config: dict, sample: int) -> None:
    from snnsweep.emulator.score import score_checkpoint, score_members

    def clock() -> tuple[float, float]:
        return time.perf_counter(), time.process_time()

    load = os.getloadavg()[0]
    w0, c0 = clock()
    together = score_members(states, [config] * len(states), episodes=10)
    w1, c1 = clock()
    picked = list(range(0, len(states), max(1, len(states) // sample)))[:sample]
    alone = [score_checkpoint(states[i], config, episodes=10) for i in picked]
    w2, c2 = clock()
    inferences = sum(s["inferences"] for s in together)
    scale = inferences / sum(s["inferences"] for s in alone)
    print(f"| {label} | {len(states)} | {inferences:,} | {w1 - w0:.1f} / {c1 - c0:.1f} | "
          f"{(w2 - w1) * scale:.0f} / {(c2 - c1) * scale:.0f} | {(c2 - c1) * scale / (c1 - c0):.1f} | {load:.1f} |", flush=True)


def population_costs(sim_time: int, sample: int) -> None:
    print(f"torch {torch.__version__}, 1 torch thread; one population, 10 episodes per member")
    print("| population | members | emulated inferences | batched: wall / CPU s | one at a time (scaled): wall / CPU s "
          "| CPU ratio | load |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    plane = [(round(0.1 * i, 1), round(0.1 * j, 1)) for i in range(11) for j in range(11)]
    cartpole = [balancing_member(a, th, sim_time, n) for n, (a, th) in enumerate(plane)]
    config = {"env_id": "CartPole-v0", "sim_time": sim_time, "timing": "reference", "readout": "leaky"}
    time_population(f"DQN CartPole-v0 4-64-64-2, T = {sim_time}", cartpole, config, sample)
    pendulum = []
    for k in range(10):
        net = SpikingNetwork([6, 400, 300, 1], [Membrane(0.5, 0.5, 1.0, sigma=0.1 * (k % 2))], [k], 5, "reference", "integrate")
        pendulum.append({**net.state_dict(), "obs_max": torch.tensor([[1.0, 1.0, 8.0]])})
    config = {"env_id": "Pendulum-v1", "sim_time": 5, "timing": "reference", "readout": "integrate", "encoding": "two-neuron"}
    time_population("TD3 Pendulum-v1 6-400-300-1, T = 5", pendulum, config, max(1, sample // 4))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="shorter timing blocks")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batches", default="1,16,256")
    parser.add_argument("--population", action="store_true", help="time scoring one population instead")
    parser.add_argument("--sim-time", type=int, default=10, help="--population: CartPole simulation time")
    parser.add_argument("--sample", type=int, default=12, help="--population: CartPole members scored one at a time")
    parser.add_argument("--json", help="also write the inference rates as JSON here")
    args = parser.parse_args()
    if args.population:
        population_costs(args.sim_time, args.sample)
        return
    dev = torch.device(args.device)
    min_time, repeats = (0.2, 3) if args.quick else (0.5, 5)
    default_threads = torch.get_num_threads()
    print(f"device {dev}, torch {torch.__version__}, default threads {default_threads}")
    print("inferences per second, wall clock / per CPU-second of the process (1 torch thread unless noted)")
    print("| network | batch | emulated | emulated, compiled | float | float, "
          f"{default_threads} threads (wall) | emulated / float (CPU) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    rows = []
    for name, (sizes, readout) in NETWORKS.items():
        net = SpikingNetwork(sizes, [Membrane(0.5, 0.5, 1.0)], [0], SIM_TIME, "chip", readout).to(dev).eval()
        chip = convert(net.cpu(), sim_time=SIM_TIME)
        net.to(dev)
        engine = ChipEngine(chip.layers, device=dev)
        compiled = ChipEngine(chip.layers, device=dev, compile=True)
        for batch in (int(b) for b in args.batches.split(",")):
            x = torch.rand(batch, sizes[0], device=dev) * 2

            def emulated(eng=engine):
                bias, _ = observation_bias(chip, x)
                v, _ = eng.run(SIM_TIME - 1, bias=bias)
                return v

            @torch.no_grad()
            def floating():
                return net(x.unsqueeze(0))[0]

            torch.set_num_threads(1)
            emu = rate(emulated, batch, min_time, repeats)
            emu_c = rate(lambda: emulated(compiled), batch, min_time, repeats)
            flt1 = rate(floating, batch, min_time, repeats)
            torch.set_num_threads(default_threads)
            fltn = rate(floating, batch, min_time, repeats)

            def pair(r):
                return f"{r[0]:,.0f} / {r[1]:,.0f}"

            print(f"| {name} | {batch} | {pair(emu)} | {pair(emu_c)} | {pair(flt1)} | {fltn[0]:,.0f} | "
                  f"{emu[1] / flt1[1]:.2f} |", flush=True)
            rows.append({"network": name, "batch": batch, "emulated": emu, "emulated_compiled": emu_c,
                         "float_one_thread": flt1, "float_default_threads": fltn,
                         "emulated_over_float_cpu": emu[1] / flt1[1]})
    if args.json:
        meta = {"device": str(dev), "torch": torch.__version__, "default_threads": default_threads,
                "load_average_1min_at_end": os.getloadavg()[0], "rates": "[wall, per CPU-second] inferences/s"}
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
