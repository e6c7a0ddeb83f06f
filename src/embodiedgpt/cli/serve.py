"""`serve` (the REST API) and `webui` (the Gradio demo)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from embodiedgpt.cli.common import need
from embodiedgpt.serving.auth import TOKEN_VARIABLE, server_token


def cmd_serve(args: argparse.Namespace) -> int:
    need("fastapi", "serve")
    need("uvicorn", "serve")
    import uvicorn

    from embodiedgpt.serving.actions import ActionServer
    from embodiedgpt.serving.app import create_app
    from embodiedgpt.serving.engine import Engine
    from embodiedgpt.serving.inputs import Limits

    token = server_token(args.host, args.no_auth)
    replies = 1 if args.no_batching else args.max_replies
    engine = Engine.from_folder(
        args.model, device=args.device, max_waiting=args.queue, max_batch=replies,
        compiled_decoding=args.compiled_decoding,
    )  # fmt: skip
    actions = None
    if args.policy:
        batch = 1 if args.no_batching else args.max_batch
        actions = ActionServer(engine, args.policy, max_batch=batch, queue_size=args.queue * 8)
    root = Path(args.allow_local_images) if args.allow_local_images else None
    limits = Limits(max_new_tokens=args.max_new_tokens, local_image_root=root)
    app = create_app(engine, actions=actions, limits=limits, token=token)
    print(f"serving {engine.name} on http://{args.host}:{args.port} (auth {'on' if token else 'off'})")
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    return 0


def cmd_webui(args: argparse.Namespace) -> int:
    need("gradio", "serve")
    from embodiedgpt.serving.engine import Engine
    from embodiedgpt.serving.webui import build_demo

    token = server_token(args.host, args.no_auth)  # with a token, Gradio asks for user "embodiedgpt" + the token
    engine = Engine.from_folder(args.model, device=args.device)
    auth = ("embodiedgpt", token) if token else None
    build_demo(engine).launch(server_name=args.host, server_port=args.port, share=False, auth=auth)
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("serve", help="the REST API: OpenAI-compatible chat, /v1/plan, /v1/act (FastAPI + uvicorn)")
    p.add_argument("--model", required=True)
    p.add_argument("--policy", help="a saved policy folder, for /v1/act")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default="cpu")
    p.add_argument("--allow-local-images", metavar="DIR", help="let image_url name local files under DIR")
    p.add_argument("--max-new-tokens", type=int, default=512, help="the most tokens a request may ask for")
    p.add_argument("--max-batch", type=int, default=16, help="act calls per forward pass")
    p.add_argument(
        "--max-replies", type=int, default=8, help="greedy chat / plan replies generated together (padded batch)"
    )
    p.add_argument("--no-batching", action="store_true", help="one act call and one reply at a time")
    p.add_argument(
        "--compiled-decoding",
        action="store_true",
        help="decode lone replies through compiled steps (faster; the first reply of each length compiles, seconds)",
    )
    p.add_argument("--queue", type=int, default=8, help="generation requests waiting at most (then 503)")
    p.add_argument("--no-auth", action="store_true", help=f"serve beyond loopback without {TOKEN_VARIABLE}")
    p.set_defaults(handler=cmd_serve)

    p = sub.add_parser("webui", help="the Gradio web demo: chat about an image or video, plans as tables")
    p.add_argument("--model", required=True)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=7860)
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-auth", action="store_true", help=f"serve beyond loopback without {TOKEN_VARIABLE}")
    p.set_defaults(handler=cmd_webui)
