"""Requests per second and p50 / p99 latency of `POST /v1/act` (or, with `--endpoint chat`, of greedy
`POST /v1/chat/completions` about an image), with and without request batching, at 1, 4 and 16 concurrent clients
(chat: 1, 8), on the `demo` preset (a random model and policy head: speed does not depend on training).

The server runs in its own process on loopback (uvicorn); each client is a process of its own (`--client-threads`:
a thread of this process) with its own HTTP connection (and session) and image, sending json-numpy images (chat: a
PNG data URL) at the demo's 112 px for `--seconds`; requests per second count the requests completed over the time
from the start to the last completion. Both servers live at once and are measured in turns (`--rounds`): the
table gives each one's medians, and each round's ratio is of two measurements seconds apart.
Run: python benchmarks/bench_serve.py [--endpoint chat]
"""

from __future__ import annotations

import argparse
import base64
import io
import multiprocessing as mp
import queue
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

STATE_DIM = 4
PLAN = "Plan: grasp the handle and pull it. Actions: 1. grasp(handle) 2. pull(handle)"


def build(root: Path) -> tuple[Path, Path]:
    from embodiedgpt import EmbodiedGPTConfig
    from embodiedgpt.control.policy import EmbodiedGPTPolicy, EmbodiedGPTPolicyConfig
    from embodiedgpt.from_scratch import new_model
    from embodiedgpt.models.policy_networks import NetworkConfig

    model = new_model(EmbodiedGPTConfig.from_preset("demo"), seed=0)
    model.save_pretrained(root / "model")
    config = NetworkConfig(resnet_layout="tiny", resnet_image_size=112)
    settings = EmbodiedGPTPolicyConfig(state_dim=STATE_DIM, action_dim=4, networks=config, model=str(root / "model"))
    EmbodiedGPTPolicy(settings, model).save_pretrained(root / "policy")
    return root / "model", root / "policy"


def serve(model: str, policy: str, port: int, max_batch: int, http: str = "auto") -> None:
    import torch
    import uvicorn

    from embodiedgpt.heap import retain_freed_memory
    from embodiedgpt.serving.actions import ActionServer
    from embodiedgpt.serving.app import create_app
    from embodiedgpt.serving.engine import Engine

    torch.set_num_threads(1)  # the clients need the other core
    retain_freed_memory()  # as `embodiedgpt serve` does (EMBODIEDGPT_RETAIN_FREED_MEMORY=0: glibc's own)
    engine = Engine.from_folder(model, max_batch=max_batch, max_waiting=64)
    app = create_app(engine, actions=ActionServer(engine, policy, max_batch=max_batch, queue_size=256))
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="error", http=http)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _png_url(image: np.ndarray) -> str:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def _client(url: str, index: int, endpoint: str, seconds: float, ready: Any, results: Any) -> None:
    """One client: its own connection (and session) and image, sending for `seconds` once every client and the
    parent are `ready` (a barrier); puts the list of (latency, monotonic completion time) of its requests on
    `results`."""
    image = np.random.default_rng(index).integers(0, 255, (112, 112, 3), dtype=np.uint8)
    done: list[tuple[float, float]] = []
    with httpx.Client(base_url=url, timeout=120) as client:
        if endpoint == "chat":
            content = [{"type": "text", "text": "What should the robot do next?"},
                       {"type": "image_url", "image_url": {"url": _png_url(image)}}]  # fmt: skip
            path = "/v1/chat/completions"
            body: dict = {"model": "model", "messages": [{"role": "user", "content": content}], "max_tokens": 24}
            client.post(path, json=body).raise_for_status()  # unclocked: a first reply loads (or builds) the kernels
        else:
            from embodiedgpt.serving.inputs import array_to_json  # torch with it: seconds a process

            path = "/v1/act"
            body = {"session_id": f"c{index}", "observation": {"image": array_to_json(image),
                    "state": [0.0] * STATE_DIM}}  # fmt: skip
            client.post(path, json={**body, "task": "open the drawer", "plan": PLAN}).raise_for_status()
        ready.wait()
        until = time.monotonic() + seconds
        while time.monotonic() < until:
            sent = time.perf_counter()
            client.post(path, json=body).raise_for_status()
            done.append((time.perf_counter() - sent, time.monotonic()))
    results.put(done)


def measure(
    url: str, clients: int, seconds: float, endpoint: str = "act", processes: bool = True
) -> tuple[float, float, float]:
    """(requests/s, p50 ms, p99 ms): requests completed over the time from the start to the last completion (a
    request in flight at the end counts, and so does the time it took). Each client is a process of its own, as
    clients are in use (`processes=False`: threads of this process, which share its interpreter lock)."""
    spawn = mp.get_context("spawn")
    results: Any = spawn.Queue() if processes else queue.Queue()
    ready: Any = spawn.Barrier(clients + 1) if processes else threading.Barrier(clients + 1)
    kind: Any = spawn.Process if processes else threading.Thread
    workers = [kind(target=_client, args=(url, i, endpoint, seconds, ready, results)) for i in range(clients)]
    for worker in workers:
        worker.start()
    ready.wait()  # every client has its connection (and session): the clock starts
    start = time.monotonic()
    done = [item for _ in workers for item in results.get()]
    for worker in workers:
        worker.join()
    latencies = [latency for latency, _ in done]
    p50, p99 = np.percentile(latencies, [50, 99])
    return len(done) / (max(t for _, t in done) - start), 1000 * p50, 1000 * p99


def start_server(model: Path, policy: Path, max_batch: int, http: str) -> tuple[Any, str]:
    """A server process on a free port, once it answers /healthz: (process, url)."""
    port = free_port()
    process = mp.get_context("spawn").Process(target=serve, args=(str(model), str(policy), port, max_batch, http))
    process.start()
    url = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                break
        except httpx.TransportError:
            time.sleep(0.1)
    return process, url


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=4.0, help="of each measurement")
    parser.add_argument("--rounds", type=int, default=4, help="measurements of each server, in turns")
    parser.add_argument("--clients", help="concurrent clients, comma-separated (default 1,4,16; chat 1,8)")
    parser.add_argument("--endpoint", choices=["act", "chat"], default="act")
    parser.add_argument(
        "--http", choices=["auto", "h11", "httptools"], default="auto",
        help="uvicorn's HTTP parser (auto: httptools where installed, as `embodiedgpt serve` runs it)",
    )  # fmt: skip
    parser.add_argument("--client-threads", action="store_true", help="clients as threads of one process")
    args = parser.parse_args()
    counts = [int(c) for c in (args.clients or ("1,8" if args.endpoint == "chat" else "1,4,16")).split(",")]
    size = 8 if args.endpoint == "chat" else 16
    batched = f"batched ({size})"
    runs: dict[tuple[str, int], list[tuple[float, float, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        model, policy = build(Path(tmp))
        servers = {
            batched: start_server(model, policy, size, args.http),
            "unbatched": start_server(model, policy, 1, args.http),
        }  # both live at once: their measurements take turns, seconds apart, so that the machine's drift
        # (20-40 % within minutes) meets both alike
        try:
            for _ in range(args.rounds):
                for clients in counts:
                    for label, (_, url) in servers.items():
                        measured = measure(url, clients, args.seconds, args.endpoint, not args.client_threads)
                        runs.setdefault((label, clients), []).append(measured)
        finally:
            for process, _ in servers.values():
                process.terminate()
                process.join()
    clients_as = "threads of one process" if args.client_threads else "processes"
    rounds = f"{args.rounds} rounds in turns"
    print(f"{args.endpoint}, uvicorn's HTTP parser {args.http}, clients as {clients_as}, {rounds}:")
    print("| server | clients | requests/s (median) | p50 (ms) | p99 (ms) |\n|---|---:|---:|---:|---:|")
    for (label, clients), measured in runs.items():
        rate, p50, p99 = (statistics.median(m[i] for m in measured) for i in range(3))
        print(f"| {label} | {clients} | {rate:.1f} | {p50:.1f} | {p99:.1f} |")
    for clients in counts:
        ratios = [b[0] / u[0] for b, u in zip(runs[(batched, clients)], runs[("unbatched", clients)], strict=True)]
        each = ", ".join(f"{r:.2f}x" for r in ratios)
        print(f"batched / unbatched at {clients} clients: rounds {each}; median {statistics.median(ratios):.2f}x")


if __name__ == "__main__":
    main()
