"""Control-loop rate on this CPU: one observation in, one action out, including feature extraction (the frozen
ResNet-50 and, per variant, the Embodied-former reading the cached plan) and the policy head, in fp32 and bf16.
The plan itself is generated once per episode; its cost is reported on its own.

    python benchmarks/bench_control.py [--presets demo,paper] [--steps 20] [--device cuda]

The `demo` preset runs the demo EmbodiedGPT with ResNet-50 at 112 px; `paper` the 7.9 B `paper` model is out of
reach of a 2-core CPU, so its row uses the paper's encoders at their real sizes (ViT-g/14 + Q-Former, ResNet-50 at
224 px) without the LLM, which the loop does not run between plans. `--device cuda` runs the encoders and the
head on a GPU (observations and actions still cross from and to numpy on the CPU, as in a rollout).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.control.policy import EmbodiedGPTPolicy, EmbodiedGPTPolicyConfig
from embodiedgpt.devices import device_name, usable_device
from embodiedgpt.from_scratch import new_model
from embodiedgpt.heap import retain_freed_memory
from embodiedgpt.keys import OBS_STATE, image_key
from embodiedgpt.models.policy_networks import NetworkConfig

PRESETS = {"demo": ("demo", 112), "paper": ("paper", 224)}
VARIANTS = ("embodiedgpt", "no-closed-loop", "r3m")


def model_for(preset: str):
    config = EmbodiedGPTConfig.from_preset(preset)
    if preset == "paper":  # the encoders only: a 2-layer stand-in LLM keeps memory in reach (it is not run)
        config = config.with_overrides(
            {
                "language.num_hidden_layers": 2,
                "adapter.num_layers": 2,
                "vision.dtype": "float32",
                "language.dtype": "float32",
                "image_token_id": 4,  # the ids of the project's own tokenizer (no LLaMA tokenizer here)
                "video_token_id": 5,
            }
        )
    return new_model(config)


def rate(policy: EmbodiedGPTPolicy, obs: dict, steps: int) -> tuple[float, float]:
    """(plan seconds, actions per second over `steps` steps after the planning step)."""
    policy.reset()
    start = time.perf_counter()
    policy.select_action(obs)  # plans, then acts
    plan = time.perf_counter() - start
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        policy.select_action(obs)
        times.append(time.perf_counter() - start)
    return plan, 1.0 / statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--presets", default="demo")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--device", default="cpu", help="where the policy runs: cpu, cuda or cuda:N")
    args = parser.parse_args()
    try:
        device = usable_device(args.device, "--device")
    except ValueError as error:
        parser.error(str(error))
    retain_freed_memory()  # as every embodiedgpt command does (EMBODIEDGPT_RETAIN_FREED_MEMORY=0: glibc's own)
    rows = []
    for name in args.presets.split(","):
        preset, size = PRESETS[name]
        model = model_for(preset)
        obs = {
            image_key("left"): np.random.default_rng(0).integers(0, 255, (1, size, size, 3), dtype=np.uint8),
            OBS_STATE: np.zeros((1, 4), np.float32),
            "task": np.array(["open the drawer"]),
        }
        for dtype in (torch.float32, torch.bfloat16):
            for variant in VARIANTS:
                precision = "bf16" if dtype == torch.bfloat16 else "fp32"
                config = EmbodiedGPTPolicyConfig(
                    variant, state_dim=4, networks=NetworkConfig(resnet_image_size=size), precision=precision,
                    plan_tokens=32, device=args.device,
                )  # fmt: skip
                plan, hz = rate(EmbodiedGPTPolicy(config, model).eval(), obs, args.steps)
                rows.append((name, str(dtype).removeprefix("torch."), variant, hz, plan))
    print(f"control loop, batch 1, {args.steps} steps after the planning step, on {device_name(device)}")
    print("| preset | dtype | variant | actions/s | plan (s, once per episode) |\n|---|---|---|---:|---:|")
    for name, dtype, variant, hz, plan in rows:
        print(f"| {name} | {dtype} | {variant} | {hz:.1f} | {plan:.2f} |")


if __name__ == "__main__":
    main()
