"""Training throughput of one stage of the `demo` preset on this CPU, fp32 against bf16 autocast, and the model
FLOPs utilisation against the machine's bf16 (and fp32) matrix-multiply peak measured in the same run.

    python benchmarks/bench_train.py [--preset demo] [--stage 1] [--steps 8] [--batch 32] [--width 768] [--rounds 8]
        [--turn 3] [--precisions fp32,bf16] [--turns fp32] [--data-bound]

`--width N` widens every tower of the preset to hidden size N (feed-forward 4N, heads of 64), the layer counts
kept: matrices large enough for the matrix units to matter, unlike the demo's 192-256.

Then whole iterations (fp32, or `--turns bf16` / `bf16+frozen`) of this working tree against the training code
that issue 21 measured (`--baseline`, the last commit before its first change, read from this repository's git
history): a run of each, in a process of its own with that code's package first on the path, both started at
once; they take turns of `--turn` steps, `--rounds` times, so that the two codes' steps are seconds apart and this
machine's drift moves both alike.

`--data-bound` then runs this working tree against itself with every step's batch prepared once and reused
(the first `REUSED` steps' batches, in turn), in turns the same way: what data preparation still costs the step,
the most that making it cheaper could give.

FLOPs per step are counted by torch's FlopCounterMode on a real training step (forward and backward of the frozen
and the trained parts, as they run), not estimated from the parameter count.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import TypedDict

import numpy as np
import torch
from PIL import Image
from torch.utils.flop_counter import FlopCounterMode

from embodiedgpt.models import fp32_products
from embodiedgpt.training.config import TrainConfig
from embodiedgpt.training.data import StageData, collate
from embodiedgpt.training.stages import apply_stage
from embodiedgpt.training.trainer import Trainer, build_model

CAPTIONS = [
    "a robot arm reaches for the red cup on the wooden table",
    "the gripper opens the top drawer of the white cabinet",
    "a green apple lies in a bowl next to the sink",
    "the kettle stands on the left burner of the stove",
]


ROOT = Path(__file__).resolve().parents[1]
FILED_AT = "387aef5"  # the last commit before issue 21's first change: the training code the issue measured


class Turn(TypedDict):
    seconds: list[float]  # each step's wall clock, data preparation, optimiser and logging included
    faults_per_step: float  # minor page faults: glibc handing freed memory back to the kernel shows here


WARM_UP_STEPS = 2  # left out of every rate: the first steps allocate and warm the caches
# name -> (the training precision, the model's overrides): the frozen towers stored in bf16 ("bf16+frozen") need
# no per-step casts
VARIANTS = {
    "fp32": ("fp32", {}),
    "bf16": ("bf16", {}),
    "bf16+frozen": ("bf16", {"vision.dtype": "bfloat16", "language.dtype": "bfloat16"}),
}
REUSED = 4  # batches prepared, then reused in turn, by a run that leaves data preparation out (--data-bound)
# A training run that stops after its warm-up steps and after every `turn` steps, reports those steps on stdout
# and waits for a line on stdin before it goes on: two such runs take turns step by step. With "reuse" as its
# third argument, each step takes the batch of step % REUSED, prepared once.
TAKING_TURNS = f"""
import json, resource, sys, time
from embodiedgpt.training.config import TrainConfig
from embodiedgpt.training.trainer import Trainer
config, turn = json.loads(sys.argv[1]), int(sys.argv[2])
if sys.argv[3:] == ["reuse"]:
    prepared, prepare = {{}}, Trainer._batch_of
    def reused(self, data, step, processor):
        if step % {REUSED} not in prepared:
            prepared[step % {REUSED}] = prepare(self, data, step, processor)
        return prepared[step % {REUSED}]
    Trainer._batch_of = reused
marks, faults = [time.perf_counter()], [0]
def take_turns(info):
    marks.append(time.perf_counter())
    if info.step >= {WARM_UP_STEPS} and (info.step - {WARM_UP_STEPS}) % turn == 0:
        seconds = [b - a for a, b in zip(marks, marks[1:])]
        done = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults[0]
        print(json.dumps({{"seconds": seconds, "faults_per_step": done / len(seconds)}}), flush=True)
        sys.stdin.readline()
        marks[:], faults[0] = [time.perf_counter()], resource.getrusage(resource.RUSAGE_SELF).ru_minflt
Trainer(TrainConfig(**config), progress=False).run(callbacks=[take_turns])
"""


def matmul_peak(dtype: torch.dtype, size: int = 2048, repeats: int = 10, budget_s: float = 2.0) -> float:
    """FLOP/s of a square matrix product as this tree's linear layers run it (fp32: through oneDNN where
    models/fp32_products.py routes them there, 2.2x MKL's rate on the AVX-512 AMD EPYC), best of `repeats` (fewer
    once `budget_s` is spent: without bf16 units a bf16 product of this size took a minute on one machine)."""
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    start = time.perf_counter()
    fp32_products.linear(a, b)
    best = time.perf_counter() - start
    for _ in range(repeats):
        if time.perf_counter() - start > budget_s:
            break
        began = time.perf_counter()
        fp32_products.linear(a, b)
        best = min(best, time.perf_counter() - began)
    return 2 * size**3 / best


def write_data(root: Path, count: int) -> str:
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    rows = []
    for i in range(count):
        Image.fromarray(rng.integers(0, 255, (160, 160, 3), dtype=np.uint8)).save(root / "images" / f"{i}.png")
        caption = f"{CAPTIONS[i % len(CAPTIONS)]}, view {i}"  # every answer its own text, as in real data
        rows.append(f'{{"image": "{i}.png", "caption": "{caption}"}}\n')
    (root / "pairs.jsonl").write_text("".join(rows))
    return f"image-text:{root / 'pairs.jsonl'},root={root / 'images'}"


def _onednn_linear_flops(x_shape: list[int], weight_shape: list[int], *_: object, **__: object) -> int:
    """FlopCounterMode's count of oneDNN's linear (models/fp32_products.py), an operator it does not know."""
    return 2 * math.prod(x_shape) * weight_shape[0]


def flops_per_step(config: TrainConfig) -> int:
    """Counted on one global batch (all micro-batches) of the same data and model."""
    sources = config.sources
    records = [s.records() for s in sources]
    model = build_model(config, lambda: [m.content for rs in records for r in rs for m in r.conversation])
    apply_stage(model, config.stage)
    assert model.processor is not None
    data = StageData(sources, records, model.processor, seed=0, val_fraction=0.0, augmentation=None)
    counter = FlopCounterMode(display=False, custom_mapping={torch.ops.mkldnn._linear_pointwise: _onednn_linear_flops})
    with counter:
        batch = collate(data.train_examples(0, config.batch_size, 0, 1).examples, model.processor)
        model(**batch, answer_loss_only=True).loss.backward()  # what the trainer runs
    return counter.get_total_flops()


def steady_steps(config: TrainConfig) -> list[dict]:
    """The logged steps of a run of `config` after the warm-up steps."""
    return Trainer(config, progress=False).run().history["train"][WARM_UP_STEPS:]


def sources_at(revision: str, into: Path) -> Path:
    """The package sources (`src/`) of `revision` of this repository, extracted under `into`."""
    try:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", revision, "src"], check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as error:
        raise SystemExit(f"--baseline {revision}: not readable from the git history of {ROOT} ({error})") from error
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(into, filter="data")
    return into / "src"


def in_turns(
    code: dict[str, Path], config: dict, rounds: int, turn: int, reusing: frozenset[str] = frozenset()
) -> dict[str, list[Turn]]:
    """Runs of `config` by each package of `code` at once, which take turns of `turn` steps, `rounds` times: a
    turn of one, then of the other, a few seconds apart, so that this machine's drift (20-100 % within minutes)
    moves both alike. While one computes, the other waits in its callback, its next batch already prepared. The
    runs named in `reusing` prepare REUSED batches and reuse them."""
    steps = WARM_UP_STEPS + rounds * turn
    workers = {
        name: start_run(sources, config | {"steps": steps, "out": f"{config['out']}-{name}"}, turn, name in reusing)
        for name, sources in code.items()
    }
    turns: dict[str, list[Turn]] = {name: [] for name in code}
    try:
        for worker in workers.values():
            report(worker)  # the warm-up steps, which the two runs took at the same time
        for _ in range(rounds):
            for name, worker in workers.items():
                go(worker)
                turns[name].append(report(worker))
        for worker in workers.values():
            go(worker)
            if worker.wait():
                raise SystemExit(f"a training run failed (exit status {worker.returncode}); its error is above")
    finally:
        for worker in workers.values():
            worker.kill()
    return turns


def start_run(sources: Path, config: dict, turn: int, reuse: bool = False) -> subprocess.Popen:
    """A run of `config` by the package in `sources` that takes turns of `turn` steps (TAKING_TURNS), reusing
    REUSED prepared batches with `reuse`."""
    command = [sys.executable, "-c", TAKING_TURNS, json.dumps(config), str(turn), *(["reuse"] if reuse else [])]
    environ = os.environ | {"PYTHONPATH": str(sources)}
    return subprocess.Popen(command, env=environ, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def go(worker: subprocess.Popen) -> None:
    assert worker.stdin is not None
    worker.stdin.write("go\n")
    worker.stdin.flush()


def report(worker: subprocess.Popen) -> Turn:
    assert worker.stdout is not None
    line = worker.stdout.readline()
    if not line:
        raise SystemExit(f"a training run ended before its turn (exit status {worker.wait()}); its error is above")
    return json.loads(line)


def widened(width: int | None) -> dict[str, int]:
    """Dotted model overrides that widen the vision, former and language towers to `width`."""
    if width is None:
        return {}
    if width % 64:
        raise SystemExit(f"--width must be a multiple of 64 (heads of 64), got {width}")
    sizes = {"hidden_size": width, "intermediate_size": 4 * width, "num_attention_heads": width // 64}
    towers = ("vision", "former", "language")
    overrides = {f"{tower}.{name}": value for tower in towers for name, value in sizes.items()}
    return overrides | {"language.num_key_value_heads": width // 64}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--stage", type=int, default=1)
    parser.add_argument("--steps", type=int, default=8, help="steps of the fp32 / bf16 runs")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--width", type=int, default=None, help="widen every tower to this hidden size")
    parser.add_argument("--rounds", type=int, default=8, help="turns of the old and the new code's runs")
    parser.add_argument("--turn", type=int, default=3, help="steps of a run's turn")
    parser.add_argument("--baseline", default=FILED_AT, help="the git revision whose training code is 'before'")
    parser.add_argument("--precisions", default="fp32,bf16", help="fp32 alone where bf16 has no hardware support")
    parser.add_argument(
        "--turns",
        default="fp32",
        choices=sorted(VARIANTS),
        help="the precision of the runs in turns (bf16+frozen: bf16 autocast, the frozen towers stored in bf16)",
    )
    parser.add_argument(
        "--data-bound", action="store_true", help="also this tree against itself with its batches prepared once"
    )
    args = parser.parse_args()
    if "fp32" not in args.precisions.split(","):
        parser.error(f"--precisions {args.precisions}: fp32 is the baseline of every ratio; give fp32 or fp32,bf16")
    wide = widened(args.width)
    peaks = {"fp32": matmul_peak(torch.float32), "bf16": matmul_peak(torch.bfloat16)}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        spec = write_data(Path(tmp) / "data", 4 * args.batch)
        base = {"stage": args.stage, "preset": args.preset, "data": [spec], "steps": args.steps}
        base |= {"batch_size": args.batch, "micro_batch_size": args.batch, "val_fraction": 0.0, "log_every": 1}
        base |= {"tensorboard": False, "save_every": 10_000, "model": wide}
        flops = flops_per_step(TrainConfig(**base, out=str(Path(tmp) / "count")))
        for name, (precision, model) in [(n, v) for n, v in VARIANTS.items() if v[0] in args.precisions.split(",")]:
            config = TrainConfig(**base | {"model": wide | model}, precision=precision, out=str(Path(tmp) / name))
            history = steady_steps(config)
            samples = statistics.median(r["samples_per_s"] for r in history)
            tokens = statistics.median(r["tokens_per_s"] for r in history)
            achieved = flops * samples / args.batch
            rows.append((name, samples, tokens, achieved, achieved / peaks["bf16"], achieved / peaks[precision]))
        precision, model = VARIANTS[args.turns]
        taking_turns = base | {"precision": precision, "model": wide | model}
        code = {"before": sources_at(args.baseline, Path(tmp) / "before"), "now": ROOT / "src"}
        turns = in_turns(code, taking_turns | {"out": str(Path(tmp) / "turns")}, args.rounds, args.turn)
        if args.data_bound:
            same = {"before": ROOT / "src", "now": ROOT / "src"}
            bound_config = taking_turns | {"out": str(Path(tmp) / "bound")}
            bound = in_turns(same, bound_config, args.rounds, args.turn, frozenset({"now"}))
    width = f", every tower {args.width} wide" if args.width else ""
    print(f"stage {args.stage} of the {args.preset!r} preset{width}, batch {args.batch}, {args.steps} steps, this CPU")
    print(
        f"{flops / 1e9:.1f} GFLOP per step (FlopCounterMode); matmul peak fp32 {peaks['fp32'] / 1e9:.1f} "
        f"GFLOP/s, bf16 {peaks['bf16'] / 1e9:.1f} GFLOP/s (measured now)\n"
    )
    print(
        "| precision | samples/s | vs fp32 | tokens/s | achieved TFLOP/s | MFU vs bf16 peak | MFU vs own-dtype peak |"
    )
    print("|---|---|---|---|---|---|---|")
    bf16_units = peaks["bf16"] > peaks["fp32"]  # else a "bf16 peak" is fp32 arithmetic behind conversions
    for precision, samples, tokens, achieved, mfu_bf16, mfu_own in rows:
        against_bf16 = f"{100 * mfu_bf16:.1f} %" if bf16_units else "n/a (no bf16 units)"
        print(
            f"| {precision} | {samples:.2f} | {samples / rows[0][1]:.2f}x | {tokens:.0f} | {achieved / 1e12:.3f} | "
            f"{against_bf16} | {100 * mfu_own:.1f} % |"
        )
    label = "at issue 21's filing" if args.baseline == FILED_AT else "before"
    print_in_turns(turns, args.batch, args.turns, f"{label} ({args.baseline})", "now (this working tree)")
    if args.data_bound:
        reused = f"its first {REUSED} batches reused (no data work)"
        print_in_turns(bound, args.batch, args.turns, "this working tree", reused)


def print_in_turns(turns: dict[str, list[Turn]], batch: int, variant: str, before_label: str, now_label: str) -> None:
    """Each round's two turns side by side with their page faults per step, then the median over the pooled steps
    of each run and the median of the rounds' ratios."""
    rounds, steps = len(turns["now"]), len(turns["now"][0]["seconds"])
    print(
        f"\n{variant}, whole iterations, {rounds} rounds of {steps} steps of each run in turns (after two warm-ups):\n"
    )
    print(f"| round | {before_label}, samples/s | {now_label}, samples/s | ratio | page faults / step, before / now |")
    print("|---|---|---|---|---|")
    ratios = []
    for round_, (before, now) in enumerate(zip(turns["before"], turns["now"], strict=True), start=1):
        rates = [batch / statistics.median(turn["seconds"]) for turn in (before, now)]
        ratios.append(rates[1] / rates[0])
        faults = f"{before['faults_per_step']:.0f} / {now['faults_per_step']:.0f}"
        print(f"| {round_} | {rates[0]:.2f} | {rates[1]:.2f} | {ratios[-1]:.2f}x | {faults} |")
    pooled = [batch / statistics.median(s for turn in turns[name] for s in turn["seconds"]) for name in turns]
    print(f"| all steps | {pooled[0]:.2f} | {pooled[1]:.2f} | {pooled[1] / pooled[0]:.2f}x | |")
    print(f"\nmedian of the rounds' ratios: {statistics.median(ratios):.2f}x")


if __name__ == "__main__":
    main()
