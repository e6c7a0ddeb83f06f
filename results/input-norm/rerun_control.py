"""A finished demo run's control phase again with other settings, beside its own (issue 18's input-norm check).

    .venv/bin/python results/input-norm/rerun_control.py RUN NAME key=value ...

RUN is a demo output folder (runs/demo after `make demo`); key=value are the demo's settings (`input_norm=block`).
The cells go to RUN/control-NAME; the line printed gives each variant's test success and its behaviour-cloning
loss (the mean of the last three logged, steps 800-1000).
"""

import json
import sys
import time
from pathlib import Path

from embodiedgpt.configuration import build, override
from embodiedgpt.demo.pipeline import Demo, DemoConfig

if __name__ == "__main__":  # env workers are spawned: they import this file again
    import embodiedgpt.control.benchmark as benchmark

    run, name, *assignments = sys.argv[1:]
    folder = Path(run)
    config = build(DemoConfig, json.loads((folder / "demo.json").read_text())["config"])
    config = override(config, dict(a.split("=", 1) for a in assignments))
    out = folder / f"control-{name}"
    out.mkdir(exist_ok=True)
    run_benchmark = benchmark.run_benchmark
    benchmark.run_benchmark = lambda settings, _out, **kw: run_benchmark(settings, out, **kw)  # not RUN/control
    start = time.time()
    cells = Demo(config, folder, progress=False)._control({})["cells"]
    rows = []
    for cell in cells:
        losses = [h["loss"] for h in cell["history"] if "loss" in h][-3:]
        rows.append((cell["variant"], cell["test_success"], round(sum(losses) / len(losses), 3)))
    print(folder.name, name, assignments, rows, f"{time.time() - start:.0f} s", flush=True)
