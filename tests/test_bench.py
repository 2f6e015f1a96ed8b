"""Tests of tools/bench.py's two guards that keep `make bench` under a minute on any CPU: the CPU kind
the kernels use (bf16 is measured only where it is native) and a time budget on every measurement."""

import itertools
import os
import platform
import subprocess
import sys
import time

import pytest
import torch
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import bench  # noqa: E402  (tools/ is no package)


def test_every_measurement_stops_at_its_time_budget():
    calls = []
    bench.median_ms(lambda: calls.append(time.sleep(0.05)), repeats=1000, budget_s=0.2)
    assert 3 <= len(calls) <= 6  # ~0.2 s of 0.05 s calls, not 1000
    calls.clear()
    bench.median_ms(lambda: calls.append(time.sleep(0.05)), repeats=1000, budget_s=0.0)
    assert len(calls) == 1  # at least one, so there is a median
    calls.clear()
    bench.median_ms(lambda: calls.append(None), repeats=7)
    assert len(calls) == 7  # quick calls: the count


def test_the_cpu_kind_follows_the_kernels_not_the_chip(monkeypatch):
    for aten, onednn, amx, avx512_bf16 in itertools.product(("AVX2", "AVX512"), *[(False, True)] * 3):
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda aten=aten: aten)
        monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda onednn=onednn: onednn)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda amx=amx: amx)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda b=avx512_bf16: b)
        kernels_bf16 = aten == "AVX512" and onednn  # what ATEN_CPU_CAPABILITY / ONEDNN_MAX_CPU_ISA allow
        want = "AMX" if kernels_bf16 and amx else "AVX-512" if aten == "AVX512" else "AVX2"
        assert bench.cpu_kind() == (want, kernels_bf16 and (amx or avx512_bf16)), (
            aten,
            onednn,
            amx,
            avx512_bf16,
        )


@pytest.mark.slow
def test_forced_avx2_kernels_are_an_avx2_cpu_without_native_bf16():
    env = dict(os.environ, ATEN_CPU_CAPABILITY="avx2", ONEDNN_MAX_CPU_ISA="AVX2", OMP_NUM_THREADS="1")
    done = subprocess.run(
        [sys.executable, "-c", "import bench; print(*bench.cpu_kind())"],
        cwd=os.path.join(ROOT, "tools"),
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    kind, native_bf16 = done.stdout.strip().splitlines()[-1].split()
    assert native_bf16 == "False"
    if platform.machine().lower() in ("x86_64", "amd64"):  # elsewhere the two variables name no ISA there is
        assert kind == "AVX2"
