"""`caption`, `vqa`, `plan` and `chat`: one model folder, one image or video, generated text."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from typing import Any

from embodiedgpt.inference import GenerationOptions


def _load(args: argparse.Namespace) -> tuple[Any, Any]:
    from embodiedgpt.inference import load_visual
    from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration

    model = EmbodiedGPTForConditionalGeneration.from_pretrained(args.model)
    if model.processor is None:
        raise ValueError(f"model folder {args.model} has no processor files (tokenizer/, processor_config.json)")
    return model, load_visual(model.processor, image=args.image, video=args.video)


def _options(args: argparse.Namespace) -> GenerationOptions:
    return GenerationOptions(
        max_new_tokens=args.max_new_tokens,
        do_sample=args.sample,
        temperature=args.temperature,
        top_p=args.top_p,
        top_k=args.top_k,
        seed=args.seed,
    )


def _single_turn(args: argparse.Namespace, prompt: str) -> str:
    from embodiedgpt.inference import respond
    from embodiedgpt.processing.processor import Message

    model, visual = _load(args)
    return respond(model, [Message("human", prompt)], visual, _options(args))


def cmd_caption(args: argparse.Namespace) -> int:
    from embodiedgpt.inference import caption_prompt

    print(_single_turn(args, args.prompt or caption_prompt("image" if args.image else "video")))
    return 0


def cmd_vqa(args: argparse.Namespace) -> int:
    from embodiedgpt.inference import vqa_prompt

    print(_single_turn(args, vqa_prompt(args.question, "image" if args.image else "video", ground=args.ground)))
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from embodiedgpt.inference import plan_prompt
    from embodiedgpt.processing.plan_format import try_parse_plan

    text = _single_turn(args, plan_prompt(args.task))
    plan, error = try_parse_plan(text)
    result: dict[str, Any] = {"text": text, "plan": plan.to_dict() if plan else None}
    if error is not None:
        result["parse_error"] = error
    print(text)
    print(json.dumps(result, indent=2))
    return 0


def cmd_chat(args: argparse.Namespace) -> int:
    from embodiedgpt.inference import respond
    from embodiedgpt.processing.processor import Message

    model, visual = _load(args)
    conversation: list[Message] = []
    for text in args.message or _typed_lines("you> "):
        if text.strip().lower() in ("exit", "quit"):
            break
        if not text.strip():
            continue
        conversation.append(Message("human", text))
        reply = respond(model, conversation, visual, _options(args))
        conversation.append(Message("assistant", reply or "..."))
        print(f"assistant> {reply}", flush=True)
    return 0


def _typed_lines(prompt: str) -> Iterator[str]:
    """Lines typed at `prompt` until end of input."""
    while True:
        try:
            yield input(prompt)
        except EOFError:
            return


def _add_generation(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="a saved model folder")
    visual = parser.add_mutually_exclusive_group(required=True)
    visual.add_argument("--image", help="an image file")
    visual.add_argument("--video", help="a video file or an .npy clip (T, 3, H, W)")
    parser.add_argument("--max-new-tokens", type=int, default=128)
    parser.add_argument("--sample", action="store_true", help="sample instead of greedy decoding")
    parser.add_argument("--temperature", type=float, default=0.7)
    parser.add_argument("--top-p", type=float, default=0.9)
    parser.add_argument("--top-k", type=int, default=20)
    parser.add_argument("--seed", type=int, default=None)


def register(sub: Any) -> None:
    p = sub.add_parser("caption", help="describe an image or video")
    _add_generation(p)
    p.add_argument("--prompt", help="replace the default caption prompt")
    p.set_defaults(handler=cmd_caption)

    p = sub.add_parser("vqa", help="answer a question about an image or video")
    _add_generation(p)
    p.add_argument("--question", required=True)
    p.add_argument("--ground", action="store_true", help='prefix "In the scene shown in this image, ..."')
    p.set_defaults(handler=cmd_vqa)

    p = sub.add_parser("plan", help="chain-of-thought embodied plan, printed and as JSON")
    _add_generation(p)
    p.add_argument("--task", help="the task, when the visual input does not show it")
    p.set_defaults(handler=cmd_plan)

    p = sub.add_parser("chat", help="multi-turn chat about an image or video")
    _add_generation(p)
    p.add_argument("--message", action="append", help="scripted human turns (otherwise read from stdin)")
    p.set_defaults(handler=cmd_chat)
