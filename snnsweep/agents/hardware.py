"""What the processor can do fast, for choices a user would otherwise have to measure.

bf16 matmuls are fast only on hardware with bf16 matrix units (AMX or AVX512-BF16 on a CPU, tensor
cores on a GPU); elsewhere torch emulates them about ten times slower than float32 (measured on an
AVX2 Zen 3 core: docs/BENCHMARKS.md). So DQN defaults to float32 everywhere, TD3's `auto` picks bf16
only on a CPU with such units (`fast_matmul_dtype`), and an explicit bf16 request on other hardware
trains as asked after one notice saying what it costs. The processor's description also goes into
every trial (`cpu_model`): float results depend on its extensions.
"""
from __future__ import annotations

import functools
from pathlib import Path

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
# the extensions a float result depends on: MKL and the native kernels pick their code paths by them, so
# the same trial trained on an AVX2 and an AVX-512 processor rounds differently and (RL being chaotic)
# learns a different, equally likely run
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16")


@functools.cache
def _cpuinfo(field: str) -> str | None:
    """The first `field` line's value in Linux /proc/cpuinfo; None where there is none."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(field):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The processor's feature flags (empty where /proc/cpuinfo has none)."""
    return frozenset((_cpuinfo("flags") or "").split())


def cpu_isa() -> list[str]:
    """The processor's extensions of ISA_FLAGS that it has, in that order."""
    return [f for f in ISA_FLAGS if f in cpu_flags()]


@functools.cache
def cpu_model() -> str:
    """The CPU's model name and its extensions of ISA_FLAGS: what a trial's float arithmetic depended on."""
    if not Path("/proc/cpuinfo").exists():
        import platform

        return platform.processor() or platform.machine()
    return f"{_cpuinfo('model name') or '?'} ({', '.join(cpu_isa()) or 'no avx2'})"


def bf16_matmul_units(device_type: str) -> bool:
    """Whether `device_type` ("cpu", "cuda", ...) multiplies bf16 matrices in hardware."""
    if device_type == "cpu":
        return any(flag in cpu_flags() for flag in BF16_CPU_FLAGS)
    if device_type == "cuda":
        import torch

        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return True  # other accelerators: trust the request


def fast_matmul_dtype(device_type: str) -> str:
    """What `matmul_dtype = "auto"` (TD3's default) trains with: "bfloat16" on a CPU with bf16 matrix units,
    where TD3's products measured 1.9x (AVX512-BF16, Zen 5) to 2.4x (AMX) faster and its learning
    equal to float32's (docs/BENCHMARKS.md), else "float32" (a GPU too: not measured there). A choice by
    the processor's flags, not by a timing taken at start: the same machine always trains the same way."""
    return "bfloat16" if device_type == "cpu" and bf16_matmul_units("cpu") else "float32"


def slow_matmul_dtype_notice(requested: str, device_type: str) -> str | None:
    """The notice for a matmul dtype that this device runs slower than float32, or None."""
    if requested == "bfloat16" and not bf16_matmul_units(device_type):
        units = " or ".join(BF16_CPU_FLAGS) if device_type == "cpu" else "bf16 support"
        return (f"bf16 matmuls have no hardware units on this {device_type} (no {units}) and run about ten "
                "times slower than float32 here; float32 (the default) is the fast choice")
    return None
