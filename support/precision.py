"""support/precision.py: whether a training step computes in bf16 on this CPU (03_policy.Config.precision).

bf16 pays only where the kernels that run it have AMX tiles: a step ~1.3x faster there, 0.8x with
AVX-512-BF16 alone, 0.1x on AVX2 (03_policy.Config.precision). Three probes must agree, through torch's
private APIs: the chip has AMX tiles, ATen's vector capability is AVX512 and oneDNN may run bf16. The chip
flag ignores ATEN_CPU_CAPABILITY and ONEDNN_MAX_CPU_ISA; the other two obey them, so a CPU forced to AVX2
kernels trains in fp32 (docs/speed.md).
"""

import torch


def bf16_is_fast():
    """True where ATen's and oneDNN's kernels may use this CPU's AMX tiles (the probes above)."""
    return (
        torch.cpu._is_amx_tile_supported()
        and torch.backends.cpu.get_cpu_capability() == "AVX512"
        and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    )


def train_in_bf16(precision):
    """Config.precision -> whether training computes in bf16: "bf16" yes, "fp32" no, "auto" where
    bf16_is_fast(). Decided when the policy is built, on the machine that trains; a rollout computes in fp32
    whatever it says."""
    return precision == "bf16" or precision == "auto" and bf16_is_fast()
