"""The protocol runner end to end on a tiny set-up: demonstrations, features, behaviour cloning, evaluation,
tables, plots and videos that agree with results.json; a second run resumes and redoes nothing."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pytest
from safetensors.torch import load_file

from embodiedgpt.cli import main
from embodiedgpt.configuration import build
from embodiedgpt.control.bc import BCConfig
from embodiedgpt.control.benchmark import BenchmarkConfig, protocol, run_benchmark
from embodiedgpt.models.policy_networks import NetworkConfig

pytest.importorskip("metaworld")


@pytest.mark.slow
def test_tiny_benchmark_runs_every_cell_and_reports_what_it_measured(tmp_path, model, monkeypatch):
    import embodiedgpt.control.benchmark as benchmark

    evaluations: list[tuple[int, int]] = []  # (first reset's seed, resets) of every evaluation

    def counted(*args, **kwargs):
        evaluations.append((args[5], args[4]))
        return evaluate(*args, **kwargs)

    evaluate = benchmark.evaluate
    monkeypatch.setattr(benchmark, "evaluate", counted)
    model.save_pretrained(tmp_path / "model")
    config = protocol(
        "quick", "metaworld", tasks=("drawer-open-v3",), model=str(tmp_path / "model"), validation_episodes=1,
        variants=("embodiedgpt", "no-cot", "r3m"), demos=(2,), seeds=2, episodes=2, horizon=40, num_envs=1,
        plan_tokens=8, bc=BCConfig(steps=300, eval_every=150), terminate_on_success=False, proprioception=False,
        networks=NetworkConfig(resnet_layout="tiny", resnet_image_size=64),
    )  # fmt: skip
    out = tmp_path / "out"
    report = run_benchmark(config, out, progress=False)
    assert report["skipped"] == {"no-cot": "variant no-cot needs --caption-model (a saved EmbodiedGPT folder)"}
    assert "randomly initialised tiny" in report["global_encoder"]
    cells = report["cells"]
    assert [(c["variant"], c["seed"]) for c in cells] == [("embodiedgpt", 0), ("r3m", 0), ("embodiedgpt", 1),
                                                          ("r3m", 1)]  # seed by seed  # fmt: skip
    for seed in (0, 0, 1, 1):  # two checkpoints on 1 validation reset, the chosen one on 2 test resets
        assert evaluations[:3] == [(20_000 + 1000 * seed, 1)] * 2 + [(10_000 + 1000 * seed, 2)]
        del evaluations[:3]
    for cell in cells:
        losses = [row["loss"] for row in cell["history"] if "loss" in row]
        assert losses[-1] < losses[0]  # behaviour cloning fits the demonstrations
        assert [row["step"] for row in cell["history"] if "success_rate" in row] == [150, 300]
        kept = json.loads((out / cell["folder"] / "eval/eval_info.json").read_text())
        assert kept["success_rate"] == cell["test_success"]  # the kept rollouts are the chosen policy's test run
        assert kept["seed"] == 10_000 + 1000 * cell["seed"]  # on the test resets, not the validation ones
        assert [e["steps"] for e in kept["per_episode"]] == [40, 40]  # every episode runs its whole horizon
        policy = json.loads((out / cell["folder"] / "policy/config.json").read_text())
        assert policy["state_dim"] == 0  # only visual observations
        assert (out / cell["folder"] / "policy/model.safetensors").is_file()
    rows = {r["method"]: r for r in csv.DictReader((out / "table.csv").open())}
    for name in ("embodiedgpt", "r3m"):
        values = [c["test_success"] for c in cells if c["variant"] == name]
        assert float(rows[name]["test_mean"]) == pytest.approx(np.mean(values), abs=1e-4)
        assert int(rows[name]["cells"]) == 2
        assert f"| {name} | {100 * np.mean(values):.1f} [" in (out / "table.md").read_text()
    assert "skipped no-cot" in (out / "table.md").read_text()
    assert (out / "success_metaworld_2demos.png").stat().st_size > 0
    assert (out / "videos/best.mp4").stat().st_size > 0 and (out / "videos/worst.mp4").is_file()
    assert json.loads((out / "results.json").read_text())["cells"] == cells

    with pytest.raises(ValueError, match="holds a benchmark with other episodes"):
        run_benchmark(replace(config, episodes=3), out, progress=False)
    stamps = {c["folder"]: (out / c["folder"] / "result.json").stat().st_mtime_ns for c in cells}
    again = run_benchmark(config, out, progress=False)  # resumes: every cell is done already
    assert again["cells"] == cells
    written = json.loads((out / "config.json").read_text())
    del written["device"]  # as benchmarks were written before the setting: read as its default
    (out / "config.json").write_text(json.dumps(written))
    assert run_benchmark(config, out, progress=False)["cells"] == cells
    with pytest.raises(ValueError, match="holds a benchmark with other device"):
        run_benchmark(replace(config, device="cuda:3"), out, progress=False)
    assert stamps == {c["folder"]: (out / c["folder"] / "result.json").stat().st_mtime_ns for c in cells}
    wider = run_benchmark(replace(config, num_envs=2), out, progress=False)  # how cells run, not what they measure
    assert wider["cells"] == cells and json.loads((out / "config.json").read_text())["num_envs"] == 2
    (out / cells[-1]["folder"] / "result.json").unlink()  # a cell still to run (in another process, say)
    partial = run_benchmark(config, out, progress=False, report_only=True)
    assert partial["cells"] == cells[:-1] and not (out / cells[-1]["folder"] / "result.json").exists()
    assert "| embodiedgpt |" in (out / "table.md").read_text()


def test_a_benchmark_belongs_to_its_weights_not_to_their_path(tmp_path, model):
    import torch

    model.save_pretrained(tmp_path / "model")
    config = protocol("quick", "metaworld", model=str(tmp_path / "model"))
    out = tmp_path / "out"
    first = run_benchmark(config, out, progress=False, report_only=True)
    model.save_pretrained(tmp_path / "moved")  # the same weights elsewhere resume the same cells
    elsewhere = replace(config, model=str(tmp_path / "moved"))
    moved = run_benchmark(elsewhere, out, progress=False, report_only=True)
    assert moved["weights"] == first["weights"] and set(first["weights"]) == {"model"}
    assert json.loads((out / "weights.json").read_text()) == first["weights"]
    assert build(BenchmarkConfig, json.loads((out / "config.json").read_text())) == elsewhere  # a --config again
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    model.save_pretrained(tmp_path / "model")  # retrained in place: its cells and caches are stale
    with pytest.raises(ValueError, match="holds cells computed from other weights of model"):
        run_benchmark(config, out, progress=False, report_only=True)


def test_the_cli_sets_the_policy_heads_input_norm():
    from embodiedgpt.cli import build_parser
    from embodiedgpt.cli.control import benchmark_config

    base = ["control", "benchmark", "--suite", "metaworld", "--protocol", "cpu"]
    assert benchmark_config(build_parser().parse_args(base)).networks.input_norm == "block"
    r3ms = benchmark_config(build_parser().parse_args([*base, "--input-norm", "batchnorm"]))
    assert r3ms.networks.input_norm == "batchnorm" and r3ms.networks.resnet_image_size == 64  # the protocol's stays


def test_the_cli_names_bad_protocol_settings(capsys):
    assert main(["control", "benchmark", "--suite", "metaworld", "--demos", "ten"]) == 2
    assert "expected comma-separated integers" in capsys.readouterr().err
    assert main(["control", "benchmark", "--suite", "kitchen", "--variants", "embodiedgpt,oracle"]) == 2
    assert "variant 'oracle'" in capsys.readouterr().err


@pytest.mark.slow
def test_a_fine_tuned_cell_saves_its_queries(tmp_path, model):
    model.save_pretrained(tmp_path / "model")
    config = protocol(
        "quick", "metaworld", tasks=("drawer-open-v3",), model=str(tmp_path / "model"), variants=("embodiedgpt",),
        demos=(1,), episodes=1, horizon=20, num_envs=1, plan_tokens=4, finetune="queries",
        bc=BCConfig(steps=100, eval_every=100), networks=NetworkConfig(resnet_layout="tiny", resnet_image_size=64),
    )  # fmt: skip
    report = run_benchmark(config, tmp_path / "out", progress=False)
    folder = tmp_path / "out" / report["cells"][0]["folder"]
    assert json.loads((folder / "policy/config.json").read_text())["finetune"] == "queries"
    tensors = {k for k in load_file(str(folder / "policy/model.safetensors")) if not k.startswith("head.")}
    assert tensors == {"instance.former.query_tokens"} | {k for k in tensors if k.startswith("global_encoder.")}
    assert list((tmp_path / "out/cache/drawer-open-v3").glob("*/episode_000000_parts.safetensors"))


def _comparable(cells: list[dict]) -> list[tuple]:
    keys = ("variant", "task", "view", "demos", "seed", "test_success")
    return sorted((*(c[k] for k in keys), json.dumps(c["history"])) for c in cells)


@pytest.mark.slow
def test_local_workers_and_ray_give_the_sequential_results(tmp_path, model):
    import torch

    model.save_pretrained(tmp_path / "model")
    config = protocol(
        "quick", "metaworld", tasks=("drawer-open-v3",), model=str(tmp_path / "model"),
        variants=("embodiedgpt", "r3m"), demos=(2,), seeds=2, episodes=2, horizon=20, num_envs=1, plan_tokens=4,
        bc=BCConfig(steps=40, eval_every=40), networks=NetworkConfig(resnet_layout="tiny", resnet_image_size=32),
        size=32,
    )  # fmt: skip
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each of two workers on this machine's two cores
    try:
        sequential = run_benchmark(config, tmp_path / "sequential", progress=False)["cells"]
    finally:
        torch.set_num_threads(threads)
    demos = str(tmp_path / "sequential" / "demos")
    spread = run_benchmark(replace(config, demos_dir=demos), tmp_path / "workers", progress=False, workers=2)
    assert len(sequential) == 4 and _comparable(spread["cells"]) == _comparable(sequential)

    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        on_ray = run_benchmark(replace(config, demos_dir=demos), tmp_path / "ray", progress=False, runner="ray")
    finally:
        ray.shutdown()
    assert _comparable(on_ray["cells"]) == _comparable(sequential)
    with pytest.raises(ValueError, match="runner 'slurm'"):
        run_benchmark(config, tmp_path / "sequential", progress=False, runner="slurm")


def test_bootstrap_interval_matches_the_binomial_interval_and_respects_strata():
    from embodiedgpt.control.benchmark_report import bootstrap_interval

    outcomes = [1] * 60 + [0] * 40
    low, high = bootstrap_interval([{"task": "t", "view": "v", "test_success": 0.6, "test_episodes": outcomes}])
    half = 1.96 * np.sqrt(0.6 * 0.4 / 100)  # the normal approximation, computed independently
    assert low == pytest.approx(0.6 - half, abs=0.02) and high == pytest.approx(0.6 + half, abs=0.02)
    same = [{"task": "t", "view": "v", "test_success": 1.0, "test_episodes": [1] * 5}]
    assert bootstrap_interval(same) == (1.0, 1.0)
    seeds = [{"task": "t", "view": "v", "test_success": s, "test_episodes": [int(s)] * 8} for s in (0.0, 1.0)]
    wide = bootstrap_interval(seeds)
    assert wide[0] == 0.0 and wide[1] == 1.0  # seeds that disagree: the interval spans both
    strata = [{"task": task, "view": "v", "test_success": s, "test_episodes": [int(s)] * 8}
              for task, s in (("a", 0.0), ("b", 1.0))]  # fmt: skip
    assert bootstrap_interval(strata) == (0.5, 0.5)  # one cell per task: each task always drawn once


def test_the_cpu_protocol_is_the_one_issue_18_asks_for():
    from embodiedgpt.control.bc import evaluation_steps

    config = protocol("cpu", "metaworld")
    assert len(config.tasks) >= 3 and {"hammer-v3", "assembly-v3"} & set(config.tasks)
    assert config.demos == (10, 25) and config.seeds >= 3 and config.episodes >= 25
    assert len(evaluation_steps(config.bc)) > 1 and config.validation_episodes  # chosen on validation resets
    assert set(config.variants) == {"embodiedgpt", "no-closed-loop", "no-cot", "r3m"}
    assert config.precision == "fp32"  # the former's features in bf16 lost probe R² (README, closed-loop control)


@pytest.mark.slow
def test_a_multitask_kitchen_policy_learns_every_task_and_reads_each_envs_task(tmp_path, model, monkeypatch):
    from embodiedgpt.control.features import FeatureExtractor

    planned: list[str] = []  # the task of every plan asked for (demonstrations and rollouts)
    texts_for = FeatureExtractor.texts_for

    def counted(self, observations, tasks):
        planned.extend(tasks)
        return texts_for(self, observations, tasks)

    monkeypatch.setattr(FeatureExtractor, "texts_for", counted)
    model.save_pretrained(tmp_path / "model")
    tasks = ("microwave", "light-switch")
    config = protocol(
        "quick", "kitchen", tasks=tasks, model=str(tmp_path / "model"), variants=("embodiedgpt",), demos=(2,),
        episodes=2, horizon=10, num_envs=2, plan_tokens=4, size=32, multitask=True,
        bc=BCConfig(steps=60, eval_every=60), networks=NetworkConfig(resnet_layout="tiny", resnet_image_size=32),
    )  # fmt: skip
    out = tmp_path / "out"
    (cell,) = run_benchmark(config, out, progress=False)["cells"]
    assert cell["task"] == "multitask" and list(cell["per_task"]) == list(tasks)
    assert all(len(won) == 2 for won in cell["per_task"].values())
    assert cell["test_episodes"] == cell["per_task"]["microwave"] + cell["per_task"]["light-switch"]
    texts = ["open the microwave door", "turn on the light switch"]
    assert planned.count(texts[0]) == planned.count(texts[1]) == 2 + 2  # 2 demonstrations, 2 test resets each
    assert json.loads((out / cell["folder"] / "policy/config.json").read_text())["task"] == ""  # the env's own
    assert len(cell["plans"]) == 2
    for task in tasks:  # both tasks' demonstrations, cached per task as a single-task cell would
        assert len(list((out / "cache" / task).glob("*/episode_*.safetensors"))) == 2
        assert (out / cell["folder"] / "eval" / task / "eval_info.json").is_file()
    table = (out / "table.md").read_text()
    assert "Per task (one policy for all of them" in table and "| microwave | light-switch |" in table
    assert (out / "videos/best.mp4").is_file()
    with pytest.raises(ValueError, match="multitask needs at least two tasks"):
        protocol("quick", "kitchen", tasks=("microwave",), multitask=True)


def test_demonstrations_of_several_tasks_concatenate_keeping_each_episodes_text():
    import torch

    from embodiedgpt.control.bc import Demonstrations

    def part(frames: list[int], texts: list[str]) -> Demonstrations:
        n = sum(frames)
        episode = torch.cat([torch.full((k,), i) for i, k in enumerate(frames)])
        return Demonstrations(torch.rand(n, 3), torch.rand(n, 2), torch.rand(n, 1), list(texts), episode)

    a, b = part([2, 1], ["open", "open again"]), part([3], ["light"])
    joined = Demonstrations.concatenate([a, b])
    assert joined.texts == ["open", "open again", "light"] and joined.episode.tolist() == [0, 0, 1, 2, 2, 2]
    torch.testing.assert_close(joined.features, torch.cat([a.features, b.features]))
    with pytest.raises(ValueError, match="at least one"):
        Demonstrations.concatenate([])
