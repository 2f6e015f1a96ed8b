"""tools/bench.py: every speed number docs/speed.md quotes, measured in one run
(`make bench`, < 1 min on any CPU).

    render ms per frame, per camera       00_world.World.render (third-person with its cached table, wrist)
    control steps/s of the closed loop    05_rollout.evaluate: the expert, and VP-VLA with an untrained policy
    policy ms per chunk                   VPPolicy.predict_chunk (batch of one, as in a rollout)
    planner ms per call                   01_planner.Planner with the stub VLM (the paper's VLM: 780 ms)
    training samples/s                    03_policy.train_step_time (32 action samples + 8 key frames)
    achieved GFLOP/s                      torch.utils.flop_counter over one training step, next to this
                                          machine's fp32 and bf16 matmul peaks (2048 x 2048); bf16 only where
                                          the kernels have it natively (emulated, one call takes ~13 s)

The first line and the last (one JSON object with every number) name the CPU kind the kernels use: AMX,
AVX-512 or AVX2 (ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 give any x86 CPU a laptop's AVX2 kernels).
This machine's load is noisy: numbers are medians, of fewer calls once a measurement's time budget is spent.
"""

import importlib
import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
world_lib = importlib.import_module("00_world")
from support import cli  # noqa: E402  (the command line every script shares)

tasks = importlib.import_module("tasks")
planner_lib = importlib.import_module("01_planner")
policy_lib = importlib.import_module("03_policy")
rollout = importlib.import_module("05_rollout")


@dataclass
class Config:
    """No flags: every number is measured at the budget docs/speed.md quotes (`--help` says what is
    measured)."""


def cpu_kind():
    """-> (AMX / AVX-512 / AVX2 / ATen's name for others, native bf16?) as the kernels of this process see it.
    The chip flags (torch.cpu._is_*_supported) ignore ATEN_CPU_CAPABILITY and ONEDNN_MAX_CPU_ISA; ATen's
    capability and oneDNN's bf16 probe obey them, so they go first (support/precision.py asks the same
    three)."""
    aten = torch.backends.cpu.get_cpu_capability()  # "AVX512" on an AMX CPU too
    onednn_bf16 = aten == "AVX512" and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    amx = onednn_bf16 and torch.cpu._is_amx_tile_supported()
    native_bf16 = amx or (onednn_bf16 and torch.cpu._is_avx512_bf16_supported())
    return ("AMX" if amx else {"AVX512": "AVX-512"}.get(aten, aten)), native_bf16


def median_ms(fn, repeats, budget_s=1.0):
    """Median of `repeats` calls, or of fewer once budget_s is spent (at least one): a slow CPU gets fewer
    samples, not a longer bench."""
    times, begin = [], time.perf_counter()
    while len(times) < repeats and (not times or time.perf_counter() - begin < budget_s):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def matmul_peak_gflops(dtype, n=2048, repeats=10):
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b  # warm-up
    return 2 * n**3 / (median_ms(lambda: a @ b, repeats) / 1e3) / 1e9


def render_ms(world):
    world.reset(tasks.get("one_step").sample("id", world_lib.episode_rng(0, 0)), tasks.load)
    third = median_ms(
        lambda: world.render(world.third_view, world.third_proj, True, background=world.third_background), 30
    )
    wrist = median_ms(
        lambda: world.render(world.wrist_view(), world.wrist_proj, False, background=world.table_rgb), 30
    )
    return round(third, 2), round(wrist, 2)


def closed_loop(world, policy, episodes=3):
    """Control steps/s with the expert and with VP-VLA (an untrained policy: speed, not success)."""
    cfg = rollout.parse_config(["--policy", "expert", "--episodes", str(episodes), "--seed", "0"])
    expert = rollout.evaluate(cfg, rollout.ExpertAgent(), world)
    cfg = rollout.parse_config(
        ["--policy", "expert", "--episodes", str(episodes), "--seed", "0", "--max-steps", "40"]
    )
    agent = rollout.VPVLAAgent(policy)
    learned = rollout.evaluate(cfg, agent, world)
    return expert["control_steps_per_s"], learned["control_steps_per_s"], learned["policy_ms_per_chunk"]


def time_planner(planner, frame, n):
    """Mean seconds per planner invocation (t = 0 always invokes) and per step without an event."""
    start = time.perf_counter()
    for _ in range(n):
        planner.reset()
        planner.step(frame, 0.0, 0.2)
    per_call_s, start = (time.perf_counter() - start) / n, time.perf_counter()
    for _ in range(n):
        planner.step(frame, 0.0, 0.2)
    return per_call_s, (time.perf_counter() - start) / n


def training_gflop(policy, batch=32, key_batch=8):
    """FLOPs of one training step (forward + backward), counted by torch, in GFLOP."""
    R, n_img, tok = policy.resolution, len(policy.image_names), policy.tokenizer
    answer = torch.tensor(
        [tok.encode(policy_lib.prompts.grounding_json((100.0, 120.0), (30, 40, 90, 100)))] * key_batch
    )
    fake = lambda n: (
        torch.randint(0, 256, (n, n_img, 3, R, R), dtype=torch.uint8),
        torch.randint(2, len(policy.vocab), (n, 16)),
        torch.rand(n, 4),
    )
    with FlopCounterMode(display=False) as counter:
        actions, _ = policy(*fake(batch))
        _, logits = policy(*fake(key_batch), answer_ids=answer)
        (actions.abs().mean() + 0.1 * logits.float().mean()).backward()
    return counter.get_total_flops() / 1e9


def main(cfg):
    torch.manual_seed(0)
    kind, native_bf16 = cpu_kind()
    print(
        f"CPU capability {kind} (ATen {torch.backends.cpu.get_cpu_capability()}, native bf16 {native_bf16}), "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads",
        flush=True,
    )
    fp32_peak = matmul_peak_gflops(torch.float32)
    bf16_peak = matmul_peak_gflops(torch.bfloat16) if native_bf16 else None  # emulated: ~1 GFLOP/s, no peak
    print(
        f"matmul peaks (2048 x 2048): fp32 {fp32_peak:.0f} GFLOP/s, bf16 "
        f"{'not measured (emulated)' if bf16_peak is None else f'{bf16_peak:.0f} GFLOP/s'}",
        flush=True,
    )
    world = world_lib.World()
    third_ms, wrist_ms = render_ms(world)
    print(f"render: third-person {third_ms} ms per frame, wrist {wrist_ms} ms per frame", flush=True)
    policy = policy_lib.VPPolicy(policy_lib.Config(variant="full"), policy_lib.demo_vocab())
    expert_sps, loop_sps, chunk_ms = closed_loop(world, policy.eval())
    print(
        f"closed loop: {expert_sps} control steps/s with the expert, {loop_sps} with VP-VLA; "
        f"policy {chunk_ms} ms per chunk",
        flush=True,
    )
    planner = planner_lib.Planner("put the red cube in the blue tray")
    call_s, quiet_step_s = time_planner(planner, np.zeros((224, 224, 3), np.uint8), 2000)
    planner_ms, quiet_us = round(1e3 * call_s, 3), round(1e6 * quiet_step_s, 2)
    print(
        f"planner (stub VLM): {planner_ms} ms per call, {quiet_us} us per step without an event", flush=True
    )
    probe_s, _ = policy_lib.train_step_time(policy, steps=1)  # 3 steps: how many fit in ~8 s
    step_s, _ = policy_lib.train_step_time(policy, steps=int(np.clip(8 / probe_s, 3, 15)))
    gflop = training_gflop(policy)
    bf16_share = "" if bf16_peak is None else f", {100 * gflop / step_s / bf16_peak:.0f}% of bf16's"
    print(
        f"training ({'bf16' if policy.bf16 else 'fp32'}): {1e3 * step_s:.0f} ms per step, {32 / step_s:.0f} "
        f"samples/s, {gflop:.2f} GFLOP per step = {gflop / step_s:.0f} GFLOP/s "
        f"({100 * gflop / step_s / fp32_peak:.0f}% of the fp32 peak{bf16_share})",
        flush=True,
    )
    print(
        json.dumps(
            dict(
                render_third_ms=third_ms,
                render_wrist_ms=wrist_ms,
                expert_control_steps_per_s=expert_sps,
                vpvla_control_steps_per_s=loop_sps,
                policy_ms_per_chunk=chunk_ms,
                planner_ms_per_call=planner_ms,
                planner_us_per_quiet_step=quiet_us,
                train_ms_per_step=round(1e3 * step_s, 1),
                train_samples_per_s=round(32 / step_s, 1),
                train_gflop_per_step=round(gflop, 2),
                train_gflops=round(gflop / step_s, 1),
                matmul_fp32_gflops=round(fp32_peak),
                matmul_bf16_gflops=None if bf16_peak is None else round(bf16_peak),  # null: emulated
                cpu_capability=kind,
                native_bf16=native_bf16,
                threads=torch.get_num_threads(),
                train_precision="bf16" if policy.bf16 else "fp32",
            )
        )
    )


def parse_config(argv):
    return cli.parse(argv, Config)


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
