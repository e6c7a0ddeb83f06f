"""`control benchmark`: the paper's closed-loop protocol, cell by cell (resumable); `control probe`: what the
features of each variant say about where the object is."""

from __future__ import annotations

import argparse
from typing import Any

from embodiedgpt.cli.common import add_config_file, add_set, given, integers, names
from embodiedgpt.configuration import parse_assignments, read_settings, resolve

FLAGS = ("seeds", "episodes", "size", "horizon", "num_envs", "precision", "device", "pooling", "finetune", "model")


def benchmark_config(args: argparse.Namespace) -> Any:
    """The protocol's settings, then the --config file's, then the flags, then --set: one override path."""
    from embodiedgpt.control.benchmark import BenchmarkConfig, protocol

    flags: dict[str, Any] = given(args, *FLAGS, "caption_model", "r3m_path")
    flags |= {key: names(getattr(args, key)) for key in ("tasks", "variants", "views") if getattr(args, key)}
    flags |= {"demos": integers(args.demos)} if args.demos else {}
    flags |= {"projected": True} if args.projected else {}
    flags |= {"multitask": True} if args.multitask else {}
    flags |= {f"bc.{key}": value for key, value in given(args, "steps", "eval_every").items()}
    flags |= {"networks.resnet_path": args.resnet} if args.resnet else {}
    flags |= {"networks.loss": args.loss} if args.loss else {}
    flags |= {"networks.input_norm": args.input_norm} if args.input_norm else {}
    settings = read_settings(args.config, "benchmark") if args.config else {}
    base = protocol(args.protocol, args.suite).to_dict()
    return resolve(BenchmarkConfig, base, settings, flags, parse_assignments(args.set))


def cmd_control_benchmark(args: argparse.Namespace) -> int:
    from embodiedgpt.control.benchmark import run_benchmark
    from embodiedgpt.control.benchmark_report import benchmark_table

    config = benchmark_config(args)
    report = run_benchmark(
        config,
        args.out,
        progress=not args.quiet,
        workers=args.workers,
        runner=args.runner,
        report_only=args.report_only,
    )
    if report["cells"]:
        print(benchmark_table(report["cells"], config.suite)[0])
    for name, why in report["skipped"].items():
        print(f"skipped {name}: {why}")
    print(f"global features: {report['global_encoder']}")
    print(f"results {args.out}/results.json; table {args.out}/table.md; plots {args.out}/success_*.png")
    return 0


def cmd_control_probe(args: argparse.Namespace) -> int:
    from pathlib import Path

    from embodiedgpt.control.policy import EmbodiedGPTPolicyConfig, build_extractor
    from embodiedgpt.control.probe import ProbeConfig, report_table, run_probe
    from embodiedgpt.data.lerobot import EpisodeDataset
    from embodiedgpt.models.policy_networks import NetworkConfig

    demos = Path(args.demos)
    tasks = names(args.tasks) if args.tasks else sorted(p.name for p in demos.iterdir() if (p / "meta").is_dir())
    if not tasks:
        raise ValueError(f"--demos {demos}: no recorded task folders (DIR/<task>/meta/info.json) in it")
    datasets = {task: EpisodeDataset(demos / task) for task in tasks}
    settings = given(args, "stride", "folds", "pixels", "max_episodes", "plans")
    config = resolve(ProbeConfig, {}, read_settings(args.config, "probe") if args.config else {}, settings,
                     parse_assignments(args.set))  # fmt: skip
    networks = NetworkConfig(resnet_path=args.resnet, resnet_image_size=args.resnet_size)
    policy = EmbodiedGPTPolicyConfig(
        variant="embodiedgpt", camera=args.view, networks=networks, precision=args.precision,
        plan_tokens=args.plan_tokens, model=args.model, device=args.device,
    )  # fmt: skip
    report = run_probe(build_extractor(policy), datasets, args.view, config, args.out, progress=not args.quiet)
    print(report_table(report))
    print(f"results {args.out}/probe.json; table {args.out}/probe.md; chart {args.out}/probe.png")
    return 0


def register(sub: Any) -> None:
    from embodiedgpt.control.benchmark import PROTOCOLS

    control = sub.add_parser("control", help="closed-loop control: behaviour cloning and the paper's protocol")
    actions = control.add_subparsers(dest="action", required=True)
    probe = actions.add_parser(
        "probe", help="ridge probe of the gripper-to-object offset from each feature set, cross-validated by episode"
    )
    probe.add_argument("--model", required=True, help="the EmbodiedGPT model folder")
    probe.add_argument("--demos", required=True, help="a folder of recorded task folders (DIR/<task>)")
    probe.add_argument("--tasks", help="comma-separated (default: every task folder in --demos)")
    probe.add_argument("--view", default="left")
    probe.add_argument("--stride", type=int, help="probe a frame every STRIDE steps (default 5)")
    probe.add_argument("--folds", type=int, help="cross-validation folds, by episode (default 5)")
    probe.add_argument("--pixels", type=int, help="the pixel floor's side (default 28)")
    probe.add_argument("--max-episodes", type=int, help="per task (default: all)")
    probe.add_argument("--resnet", help="a local transformers ResNet-50 folder (default: random weights)")
    probe.add_argument("--resnet-size", type=int, default=64, help="z_global's input size")
    probe.add_argument("--precision", choices=["fp32", "bf16"], default="fp32")
    probe.add_argument("--device", default="cpu", help="where the encoders run: cpu, cuda or cuda:N")
    probe.add_argument("--plan-tokens", type=int, default=128)
    probe.add_argument(
        "--plans", choices=["model", "expert", "recorded"],
        help="what z_instance + plan reads: the model's plans (default), the recorded expert plans grounded on each "
        "first frame (expert), or as recorded (recorded)",
    )  # fmt: skip
    probe.add_argument("--out", default="runs/probe")
    probe.add_argument("--quiet", action="store_true")
    add_config_file(probe, "probe")
    add_set(probe, "probe")
    probe.set_defaults(handler=cmd_control_probe)
    p = actions.add_parser(
        "benchmark", help="train and evaluate every variant x task x view x demos x seed cell (resumable)"
    )
    p.add_argument("--suite", choices=["metaworld", "kitchen"], required=True)
    p.add_argument("--protocol", choices=PROTOCOLS, default="paper", help="the protocol's scale")
    add_config_file(p, "benchmark")
    p.add_argument("--tasks", help="comma-separated (default: the paper's five of the suite)")
    p.add_argument("--variants", help="comma-separated: embodiedgpt,no-closed-loop,no-cot,blip2,r3m")
    p.add_argument("--demos", help="numbers of demonstrations, e.g. 10,25")
    p.add_argument("--views", help="cameras, e.g. left,right")
    p.add_argument("--seeds", type=int)
    p.add_argument("--episodes", type=int, help="evaluation episodes at each evaluation")
    p.add_argument("--model", help="the EmbodiedGPT model folder (embodiedgpt, no-closed-loop)")
    p.add_argument("--caption-model", help="a captions-only model folder (no-cot, blip2)")
    p.add_argument("--resnet", help="a local transformers ResNet-50 folder (default: random weights, said so)")
    p.add_argument(
        "--r3m", dest="r3m_path", help="R3M's r3m_50/model.pt (downloaded yourself): the r3m variant's ResNet"
    )
    p.add_argument("--loss", choices=["gaussian", "mse"])
    p.add_argument("--input-norm", choices=["block", "batchnorm"],
                   help="the policy's input: BatchNorm per dimension, then (block, the default) each block scaled "
                        "to a total variance of 1; batchnorm: R3M's, without that")  # fmt: skip
    p.add_argument("--steps", type=int, help="behaviour-cloning steps")
    p.add_argument("--eval-every", type=int)
    p.add_argument("--size", type=int)
    p.add_argument("--horizon", type=int)
    p.add_argument("--num-envs", type=int)
    p.add_argument("--precision", choices=["fp32", "bf16"])
    p.add_argument("--device", help="where the encoders and policies run: cpu (default), cuda or cuda:N")
    p.add_argument("--pooling", choices=["flatten", "mean"])
    p.add_argument("--projected", action="store_true", help="z_instance after the language mapping layer (z')")
    p.add_argument("--finetune", choices=["none", "queries", "queries+projection"], help="default: frozen")
    p.add_argument(
        "--multitask", action="store_true", help="one policy for all --tasks (the kitchen's): only the plan says which"
    )
    p.add_argument("--workers", type=int, default=1, help="cells at once, in spawned local processes")
    p.add_argument("--runner", choices=["local", "ray"], default="local", help="ray: each cell a Ray task")
    p.add_argument("--out", default="runs/control")
    p.add_argument("--report-only", action="store_true", help="tables from the finished cells; runs none")
    p.add_argument("--quiet", action="store_true")
    add_set(p, "benchmark")
    p.set_defaults(handler=cmd_control_benchmark)
