"""Issue 18's `former_only` experiment (README, the cpu protocol): the standard demo's training phase rerun on the
standard demo's own recordings and world with a share of the questions read by the Embodied-former alone, then
the demo's probe (flattened and mean-pooled z_instance) and its held-out plans and grounded answers.

    .venv/bin/python results/former-only/experiment.py RUN FORMER_ONLY SEED [MODEL_OVERRIDES]
    e.g.  q50r 0.5 0        p7 0 0 '{"vision.patch_size": 7}'   (a ViT of 7-px patches: 16 x 16 tokens)

From the repository root, after `make demo` (runs/demo). The models go to runs/exp/RUN (each ~8 minutes of
training on 2 cores); the measurements to results/former-only/RUN.json. A rerun reuses a trained model.
"""

import json
import os
import sys
from pathlib import Path

from embodiedgpt.control.policy import EmbodiedGPTPolicyConfig, build_extractor
from embodiedgpt.control.probe import ProbeConfig, run_probe, summary
from embodiedgpt.data.lerobot import EpisodeDataset
from embodiedgpt.demo.pipeline import Demo, DemoConfig
from embodiedgpt.models.policy_networks import NetworkConfig

STANDARD = Path("runs/demo")


def main(run: str, former_only: float, seed: int, model: dict | None = None) -> None:
    saved = json.loads((STANDARD / "demo_config.json").read_text())
    settings = saved | {"variants": ["embodiedgpt"], "precision": "fp32", "former_only": former_only, "seed": seed}
    settings["model_overrides"] = saved["model_overrides"] | (model or {})
    config = DemoConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()})
    out = Path("runs/exp") / run
    out.mkdir(parents=True, exist_ok=True)
    for shared in ("world", "demos"):  # the standard demo's recordings and corpus, not rebuilt
        if not (out / shared).exists():
            os.symlink(STANDARD.resolve() / shared, out / shared)
    demo = Demo(config, out, progress=False)
    if not (out / "model").exists():
        demo._train({})
    row: dict = {"former_only": former_only, "seed": seed, "model_overrides": settings["model_overrides"]}
    for pooling in ("flatten", "mean"):
        policy = EmbodiedGPTPolicyConfig(
            variant="embodiedgpt", camera=config.control_view, precision="fp32", plan_tokens=config.plan_tokens,
            networks=NetworkConfig(resnet_layout=config.resnet_layout, resnet_image_size=config.resnet_size),
            model=str(out / "model"), pooling=pooling,
        )  # fmt: skip
        datasets = {task: EpisodeDataset(out / "demos" / task) for task in config.tasks}
        probe = ProbeConfig(stride=config.probe_stride, max_episodes=config.probe_episodes)
        folder = out / f"probe-{pooling}"
        report = run_probe(build_extractor(policy), datasets, config.control_view, probe, folder, False)
        row[pooling] = {"summary": summary(report["tasks"]),
                        "plan_effect": {t: r["plan_effect"] for t, r in report["tasks"].items()}}  # fmt: skip
    plans = demo._plans({})
    row["plans"] = {"task_accuracy": plans["task_accuracy"], "count": plans["count"]}
    row["grounding"] = plans["grounding"]["accuracy"]
    Path(f"results/former-only/{run}.json").write_text(json.dumps(row, indent=2) + "\n")
    print(json.dumps(row, indent=2))


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), json.loads(sys.argv[4]) if len(sys.argv) > 4 else None)
