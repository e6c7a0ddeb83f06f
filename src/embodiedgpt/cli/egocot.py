"""`egocot build` / `egovqa build`: the dataset builders over Ego4D-style narrations and videos."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def cmd_ego_build(args: argparse.Namespace) -> int:
    from embodiedgpt.egocot.pipeline import BuildConfig, Builder, PendingClips, Services

    services = Services(
        args.llm_base_url, args.llm_model, args.llm_local, args.clip, args.concurrency, args.budget, args.clip_bf16
    )
    sampler = services.sampler(args.out)  # checks the LLM options before anything runs
    config = BuildConfig(
        narrations=args.narrations,
        videos=args.videos,
        out=args.out,
        kind=args.kind,
        alpha=args.alpha,
        limit=args.limit,
        size=args.size,
        clip_format=args.clip_format,
        shard_size=args.shard_size,
        caption_threshold=args.caption_threshold,
        plan_threshold=args.plan_threshold,
    )
    builder = Builder(config, sampler, services.scorer())
    try:
        manifest = builder.run(ray_services=services if args.runner == "ray" else None)
    except PendingClips as pending:  # not an input error: the same command, later, finishes the build
        print(f"embodiedgpt: incomplete: {pending}", file=sys.stderr)
        return 3
    print("| stage | count |\n|---|---|")
    for name, count in manifest.counts.items():
        print(f"| {name} | {count} |")
    for reason, count in sorted(manifest.rejected.items()):
        print(f"| rejected: {reason} | {count} |")
    print(f"alpha {manifest.alpha:.2f} s; {sampler.requests} LLM requests this run; manifest {args.out}/manifest.json")
    return 0


def register(sub: Any) -> None:
    for kind in ("egocot", "egovqa"):
        group = sub.add_parser(kind, help=f"{'EgoCOT' if kind == 'egocot' else 'EgoVQA'} builder")
        p = group.add_subparsers(dest="action", required=True).add_parser("build", help=f"build {kind} from narrations")
        p.add_argument("--narrations", required=True, help="Ego4D narration.json or EgoClip .csv")
        p.add_argument("--videos", required=True, help="folder of <video_uid>.mp4")
        p.add_argument("--out", required=True)
        p.add_argument("--llm-base-url", help="an OpenAI-compatible endpoint (key from OPENAI_API_KEY)")
        p.add_argument("--llm-model")
        p.add_argument("--llm-local", help="a local transformers causal LM folder instead")
        p.add_argument("--clip", help="a local CLIP folder; without it the CLIP filter is skipped")
        p.add_argument("--limit", type=int)
        p.add_argument("--alpha", type=float, help="clip scale in seconds (default: computed; paper 4.9)")
        p.add_argument("--size", type=int, default=224)
        p.add_argument("--clip-format", choices=["npy", "mp4"], default="npy", help="how keyframes are stored")
        p.add_argument("--shard-size", type=int, default=256)
        p.add_argument("--concurrency", type=int, default=4)
        p.add_argument("--budget", type=int, help="at most this many LLM requests in this run")
        p.add_argument("--caption-threshold", type=float, default=0.2)
        p.add_argument("--plan-threshold", type=float, default=0.2)
        p.add_argument("--clip-bf16", action="store_true", help="CLIP under bf16 autocast (faster on AMX CPUs)")
        p.add_argument("--runner", choices=["local", "ray"], default="local", help="ray: shards as Ray Data tasks")
        p.set_defaults(handler=cmd_ego_build, kind=kind)
