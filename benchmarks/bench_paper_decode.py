"""Paper-size decoding at batch 1 against this machine's memory-bandwidth bound (issue 21): the `paper` preset's
language model (LLaMA-7B layout with the prefix adapter, bf16) decodes greedily from a KV cache; every token reads
every weight once, so bytes of weights / measured bandwidth is the fastest a token can be. Three paths in one run:
the adapter recomputing its prompts' keys and values at every step (before issue 21), cached, and cached with the
lean inference passes of models/lean_llama.py (what `generate` runs).

    python benchmarks/bench_paper_decode.py [--folder runs/paper-zeros] [--tokens 8] [--copy-gib 2] [--device cuda]

`--device cuda` runs the same decode on a GPU (the model moved there whole; the bandwidth is a copy in the GPU's
memory, the peak its allocator's), for the GPU figures beside the CPU ones (benchmarks/gpu_check.sh).

The weights are zeros (paper_folder.py writes them without memory); a matrix product takes as long on zeros as
on any other values. Weights are read once before timing, so the first token does not pay for page faults. The
bandwidth is measured before and after the decodes and the higher one is the bound's (on a shared VM it drifts by
a quarter within minutes: the stricter figure of the two).
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import torch

from embodiedgpt.devices import device_name, usable_device

sys.path.insert(0, str(Path(__file__).parent))
from paper_folder import write_zero_folder


def bandwidth(gib: float, device: torch.device, repeats: int = 3) -> float:
    """Bytes per second of a large tensor copy on `device` (read + write counted), best of `repeats`."""
    source = torch.ones(int(gib * 2**30) // 4, dtype=torch.float32, device=device)
    target = torch.empty_like(source)
    best = float("inf")
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        target.copy_(source)
        synchronize(device)
        best = min(best, time.perf_counter() - start)
    return 2 * source.numel() * 4 / best


def synchronize(device: torch.device) -> None:
    """Waits for `device`'s queued work, so that a wall clock around it times the work (a no-op on CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def peak_bytes(device: torch.device) -> tuple[str, int]:
    if device.type == "cuda":
        return "peak GPU memory GiB", torch.cuda.max_memory_allocated(device)
    return "peak RSS GiB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, default=Path("runs/paper-zeros"))
    parser.add_argument("--tokens", type=int, default=8)
    parser.add_argument("--copy-gib", type=float, default=2.0)
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    args = parser.parse_args()
    try:
        args.device = usable_device(args.device, "--device")
    except ValueError as error:
        parser.error(str(error))
    from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
    from embodiedgpt.models.lean_llama import lean_inference

    write_zero_folder(args.folder, dtype=torch.bfloat16)
    rate = bandwidth(args.copy_gib, args.device)
    model = EmbodiedGPTForConditionalGeneration.from_pretrained(args.folder, dtype=torch.bfloat16).to(args.device)
    llm = model.language_model
    embedding = llm.get_input_embeddings().weight  # a token reads one row of it, not the table
    weights = sum(p.numel() * p.element_size() for p in llm.parameters()) - embedding.numel() * embedding.element_size()
    if model.adapter is not None:
        weights += sum(p.numel() * p.element_size() for p in model.adapter.parameters())
    with torch.no_grad():
        for p in model.parameters():  # page every weight in before timing
            p.sum()
    rows = []
    paths = {
        "prompts recomputed": (False, False),
        "prompts cached": (True, False),
        "prompts cached, lean passes": (True, True),
    }
    for name, (cached, lean) in paths.items():  # the path before issue 21 first, generate()'s default last
        if model.adapter is not None:
            model.adapter.cache_prompts = cached
        with lean_inference(llm, model.adapter, enabled=lean):
            rows.append((name, decode_seconds(llm, args.tokens, args.device)))
    peak_name, peak = peak_bytes(args.device)  # the decodes' (before the second copy's buffers)
    rate = max(rate, bandwidth(args.copy_gib, args.device))  # this machine's bandwidth drifts: the stricter bound
    bound = weights / rate
    print(f"paper preset LLM + adapter, bf16, batch 1, {args.tokens} tokens after a 16-token prompt ({args.folder}), "
          f"on {device_name(args.device)}")  # fmt: skip
    print("| adapter | memory bandwidth GB/s | weights read per token GiB | bound s/token | measured s/token "
          f"(median) | tokens/s | of the bound | {peak_name} |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, per_token in rows:
        print(f"| {name} | {rate / 1e9:.1f} | {weights / 2**30:.2f} | {bound:.3f} | {per_token:.3f} | "
              f"{1 / per_token:.2f} | {100 * bound / per_token:.0f} % | {peak / 2**30:.2f} |")  # fmt: skip


@torch.no_grad()
def decode_seconds(llm: torch.nn.Module, tokens: int, device: torch.device) -> float:
    """Median seconds per greedy token from a KV cache after a 16-token prompt."""
    out = llm(input_ids=torch.ones(1, 16, dtype=torch.long, device=device), use_cache=True)
    cache, step_times = out.past_key_values, []
    token = out.logits[:, -1:].argmax(-1)
    for _ in range(tokens):
        synchronize(device)
        start = time.perf_counter()
        out = llm(input_ids=token, past_key_values=cache, use_cache=True)
        synchronize(device)
        step_times.append(time.perf_counter() - start)
        cache, token = out.past_key_values, out.logits[:, -1:].argmax(-1)
    return sorted(step_times)[len(step_times) // 2]


if __name__ == "__main__":
    main()
