"""Peak memory of loading a paper-size model folder (7.9 B parameters) against the size of its weights, in a
fresh process each: `from_pretrained` builds on the meta device and takes the stored tensors as its parameters,
against building the model first (random initialisation) and then loading the state into it (the old way).

    python benchmarks/bench_load.py [--folder runs/paper-zeros] [--dtype bfloat16] [--eager]

The folder is written once (config.json + a sparse model.safetensors of zeros: see paper_folder.py). safetensors
maps the file, so a load touches little; the peak is taken after every weight has been read once, as the first
forward pass does.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from paper_folder import write_zero_folder

CHILD = r"""
import json, resource, sys, time
import torch
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration as Model
folder, mode, dtype = sys.argv[1], sys.argv[2], getattr(torch, sys.argv[3])
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
start = time.perf_counter()
if mode == "meta":
    model = Model.from_pretrained(folder, dtype=dtype)
else:  # the old way: a randomly initialised model, then the state loaded into it
    from safetensors.torch import load_file
    from embodiedgpt.configs import EmbodiedGPTConfig
    model = Model(EmbodiedGPTConfig.load(folder + "/config.json"), load_pretrained_llm=False)
    model.load_state({k: v.to(dtype) for k, v in load_file(folder + "/model.safetensors").items()}, source=folder)
seconds = time.perf_counter() - start
loaded = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
with torch.no_grad():  # read every weight once, as the first forward pass does (mapped pages become resident)
    for p in model.parameters():
        p.sum()
touched = time.perf_counter() - start - seconds
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
params = sum(p.numel() for p in model.parameters())
print(json.dumps({"seconds": seconds, "touched": touched, "loaded": loaded, "peak": peak, "before": before,
                  "params": params}))
"""


def measure(folder: Path, mode: str, dtype: str) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(folder), mode, dtype], capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        return {"error": (done.stderr.strip().splitlines() or ["killed"])[-1]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, default=Path("runs/paper-zeros"))
    parser.add_argument("--dtype", default="bfloat16")
    parser.add_argument(
        "--eager", action="store_true", help="also the old way (random initialisation in fp32 first: ~32 GiB here)"
    )
    args = parser.parse_args()
    weights = write_zero_folder(args.folder, dtype=getattr(torch, args.dtype))
    gib = 2**30
    print(f"paper preset, {args.dtype}: weights {weights / gib:.2f} GiB ({args.folder})")
    print("| load | parameters | load s | RSS after load GiB | read every weight s | peak RSS GiB | peak / weights |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for mode in ("meta", *(("eager",) if args.eager else ())):
        result = measure(args.folder, mode, args.dtype)
        if "error" in result:
            print(f"| {mode} | - | - | - | - | - | failed: {result['error']} |")
            continue
        print(
            f"| {mode} | {result['params'] / 1e9:.2f} B | {result['seconds']:.1f} | {result['loaded'] / gib:.2f} | "
            f"{result['touched']:.1f} | {result['peak'] / gib:.2f} | {result['peak'] / weights:.2f} |"
        )


if __name__ == "__main__":
    main()
