"""The processor description a trial records: its model name and the extensions its floats depended on."""
from __future__ import annotations

from pathlib import Path

import pytest

from snnsweep.agents import hardware

CPUINFO = Path("/proc/cpuinfo")


@pytest.mark.skipif(not CPUINFO.exists(), reason="no /proc/cpuinfo")
def test_the_cpu_is_named_with_exactly_the_extensions_it_has():
    lines = CPUINFO.read_text().splitlines()
    flags = set(next(line for line in lines if line.startswith("flags")).split(":", 1)[1].split())
    name = next(line for line in lines if line.startswith("model name")).split(":", 1)[1].strip()
    isa = hardware.cpu_isa()
    assert isa == [f for f in hardware.ISA_FLAGS if f in flags]  # in ISA_FLAGS' order, none it lacks
    assert hardware.cpu_model() == f"{name} ({', '.join(isa) or 'no avx2'})"
    # bf16 is called fast exactly where the description names a bf16 unit
    assert hardware.bf16_matmul_units("cpu") == any(f in isa for f in hardware.BF16_CPU_FLAGS)


def test_auto_matmul_dtype_is_bf16_exactly_where_the_cpu_has_bf16_units():
    assert hardware.fast_matmul_dtype("cpu") == ("bfloat16" if hardware.bf16_matmul_units("cpu") else "float32")
    assert hardware.fast_matmul_dtype("cuda") == "float32"  # not measured on a GPU: float32 there
