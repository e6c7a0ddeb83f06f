"""Generate throughput and forward latency of the `demo` preset against transformers' own InstructBLIP built with
the same sizes, in the same process, fp32 and bf16, on this CPU. Prints a Markdown table with ratios.

    python benchmarks/bench_generate.py [--preset demo] [--new-tokens 32] [--repeats 5]

Our model runs seven ways in the same run: "lean passes" runs transformers' `generate` over the LLM's prompt
passes and decoding steps without gradients through models/lean_llama.py; "own loop" replaces `generate` by
models/decoding_loop.py (what `EmbodiedGPT.generate` runs by default); "compiled steps" adds the opt-in compiled
single-row steps of models/static_decoding.py (`model.compiled_decoding = True`; their compilation is timed apart
and printed, not in the table); "transformers' passes" runs transformers' `generate` and
LlamaForCausalLM.forward with the adapter's hooks (`model.lean_inference = False`); "prompts recomputed" is that
path with the adapter also recomputing its prompts' keys and values at every step (`adapter.cache_prompts =
False`), the path before issue 21; these two also keep bf16's own kernels for products of many rows
(`model.fp32_products = False`; models/bf16_products.py, which changes nothing on a CPU with bf16 units).
"gates open" runs the adapter's prompt attention, as a trained model does: a fresh model's gates are zero, and
the lean passes leave out what then adds exactly nothing (InstructBLIP has no adapter at all).
Every candidate makes exactly `--new-tokens` tokens (InstructBLIP and the `generate` rows by `min_new_tokens`,
the loop with the same logits processor).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from transformers import InstructBlipConfig, InstructBlipForConditionalGeneration, LogitsProcessorList
from transformers.generation.logits_process import MinNewTokensLengthLogitsProcessor

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.from_scratch import new_model
from embodiedgpt.models.decoding_loop import decode
from embodiedgpt.models.embodied_former import hf_former_config
from embodiedgpt.models.embodiedgpt import FiniteLogits
from embodiedgpt.models.language import hf_language_config
from embodiedgpt.models.lean_llama import lean_inference
from embodiedgpt.models.vision import hf_vision_config

EOS = 2  # the LLaMA config's end token (models/language.py)
# A trained adapter's gates are not zero, so its prompt attention runs (a fresh model's, at zero, adds exactly
# nothing and is left out): rows marked "gates open" set every gate to this. InstructBLIP has no adapter at all.
OPEN_GATE = 0.1


def reference_model(config: EmbodiedGPTConfig) -> InstructBlipForConditionalGeneration:
    """transformers' InstructBLIP with our sizes (no prefix adapter: it has none)."""
    hf = InstructBlipConfig(
        vision_config=hf_vision_config(config.vision).to_dict(),
        qformer_config=hf_former_config(config.former, config.vision.hidden_size).to_dict(),
        text_config=hf_language_config(config.language).to_dict(),
        num_query_tokens=config.former.num_query_tokens,
        image_token_index=config.image_token_id,
    )
    return InstructBlipForConditionalGeneration(hf).eval()


def interleaved_medians(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median seconds of each function, timed in turns (one call of each per round) so that this machine's drift
    from minute to minute falls on all of them alike."""
    for fn in fns.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--new-tokens", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    torch.manual_seed(0)
    config = EmbodiedGPTConfig.from_preset(args.preset)
    ours = new_model(config)
    assert ours.processor is not None
    theirs = reference_model(config)
    size = config.vision.image_size
    inputs = ours.processor(["Describe this image in detail, please."], images=torch.rand(1, 3, size, size)[0])
    hf_inputs = {
        "input_ids": inputs["input_ids"],
        "attention_mask": inputs["attention_mask"],
        "pixel_values": inputs["pixel_values"],
        "qformer_input_ids": inputs["former_input_ids"],
        "qformer_attention_mask": inputs["former_attention_mask"],
    }
    gen = {"max_new_tokens": args.new_tokens, "min_new_tokens": args.new_tokens, "do_sample": False}
    rows = []
    compile_seconds: dict[torch.dtype, float] = {}
    assert ours.adapter is not None
    paths = {  # (prompt cache, lean passes, compiled steps, gates open)
        "prompts recomputed": (False, False, False, False),
        "transformers' passes": (True, False, False, False),
        "lean passes": (True, True, False, False),
        "lean passes, own loop": (True, True, False, False),
        "lean passes, own loop, compiled steps": (True, True, True, False),
        "lean passes, own loop, gates open": (True, True, False, True),
        "lean passes, own loop, compiled steps, gates open": (True, True, True, True),
    }

    def in_path(path: str, fn: Callable[[], object]) -> Callable[[], object]:
        def run() -> object:
            ours.adapter.cache_prompts, ours.lean_inference, ours.compiled_decoding, gates_open = paths[path]  # type: ignore[union-attr]
            ours.adapter.gates.data.fill_(OPEN_GATE if gates_open else 0.0)  # type: ignore[union-attr]
            ours.fp32_products = ours.lean_inference  # the visual prompts' bf16 products (the lean passes' always)
            lean = lean_inference(ours.language_model, ours.adapter, ours.lean_inference, ours.compiled_decoding)
            with lean:  # as ours.generate() runs it
                return fn()

        return run

    for dtype in (torch.float32, torch.bfloat16):
        ours.to(dtype)
        theirs.to(dtype)
        pixels = inputs["pixel_values"].to(dtype)

        def forward_ours(pixels: torch.Tensor = pixels) -> object:
            return ours(**{**inputs, "pixel_values": pixels})

        def forward_theirs(pixels: torch.Tensor = pixels) -> object:
            return theirs(**{**hf_inputs, "pixel_values": pixels})

        def generate_ours(pixels: torch.Tensor = pixels) -> object:
            embeds = ours._prepare(inputs["input_ids"], pixels, inputs["former_input_ids"], None)
            return ours.language_model.generate(
                inputs_embeds=embeds, attention_mask=inputs["attention_mask"], pad_token_id=0, **gen
            )

        def decode_ours(pixels: torch.Tensor = pixels) -> object:
            """What ours.generate() runs (models/decoding_loop.py), with `gen`'s end token and minimum length."""
            embeds = ours._prepare(inputs["input_ids"], pixels, inputs["former_input_ids"], None)
            at_least = MinNewTokensLengthLogitsProcessor(0, args.new_tokens, EOS)
            processors = LogitsProcessorList([at_least, FiniteLogits()])
            return decode(
                ours.language_model, embeds, inputs["attention_mask"], max_new_tokens=args.new_tokens,
                processors=processors, eos_token_id=EOS,
            )  # fmt: skip

        def generate_theirs(pixels: torch.Tensor = pixels) -> object:
            return theirs.generate(**{**hf_inputs, "pixel_values": pixels}, pad_token_id=0, **gen)

        with torch.inference_mode():
            start = time.perf_counter()
            in_path("lean passes, own loop, compiled steps", decode_ours)()
            compile_seconds[dtype] = time.perf_counter() - start
            forward = interleaved_medians(
                {"theirs": forward_theirs} | {path: in_path(path, forward_ours) for path in paths}, args.repeats
            )
            generate = interleaved_medians(
                {"theirs": generate_theirs}
                | {path: in_path(path, decode_ours if "own loop" in path else generate_ours) for path in paths},
                args.repeats,
            )
        for path in paths:
            name = f"{str(dtype).removeprefix('torch.')}, {path}"
            tokens_per_s = (args.new_tokens / generate[path], args.new_tokens / generate["theirs"])
            rows.append((name, forward[path], forward["theirs"], *tokens_per_s))
    counts = ours.parameter_counts()
    total = sum(c["total"] for c in counts.values())
    print(
        f"preset {args.preset!r}: {total / 1e6:.1f} M parameters; {torch.get_num_threads()} threads; "
        f"prompt {inputs['input_ids'].shape[1]} tokens, {args.new_tokens} new tokens, batch 1, median of "
        f"{args.repeats} rounds, the candidates timed in turns\n"
    )
    print(
        "| dtype | forward ms (ours) | forward ms (InstructBLIP) | ratio | gen tok/s (ours) | "
        "gen tok/s (InstructBLIP) | ratio |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, f_o, f_t, g_o, g_t in rows:
        print(
            f"| {name} | {f_o * 1e3:.1f} | {f_t * 1e3:.1f} | {f_t / f_o:.2f}x | {g_o:.1f} | {g_t:.1f} | "
            f"{g_o / g_t:.2f}x |"
        )
    print("\nratio > 1 means ours is faster (forward: their time / ours; generate: our tokens/s / theirs).")
    print(
        "the first generation with compiled steps (compiling them; inductor's cache on disk shortens it in a later "
        "process): " + ", ".join(f"{str(d).removeprefix('torch.')} {s:.1f} s" for d, s in compile_seconds.items())
    )


if __name__ == "__main__":
    main()
