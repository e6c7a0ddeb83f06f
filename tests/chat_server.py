"""A local HTTP server that speaks OpenAI's chat-completions protocol with scripted replies, for the tests."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class ScriptedServer:
    """Replies in order from `script` ("429", "500", "400", "garbage", "slow", anything else = the reply text),
    then echoes the prompt and the sample seed. Counts requests and remembers their bodies."""

    def __init__(self, responder=None) -> None:
        self.responder = responder  # body -> reply text, used once the script is empty
        self.script: list[str] = []
        self.bodies: list[dict] = []
        self.lock = threading.Lock()
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with owner.lock:
                    owner.bodies.append(body | {"auth": self.headers.get("Authorization")})
                    step = owner.script.pop(0) if owner.script else None
                if step in ("429", "500", "400"):
                    self.send_response(int(step))
                    self.send_header("Retry-After", "0")
                    self.end_headers()
                    self.wfile.write(b"{}")
                    return
                if step == "slow":
                    time.sleep(0.5)
                if step is None and owner.responder is not None:
                    step = owner.responder(body)
                if step in ("429", "500", "400"):
                    self.send_response(int(step))
                    self.end_headers()
                    return
                text = step or f"{body['messages'][-1]['content']} #{body['seed']}"
                payload = (
                    b"<html>oops"
                    if step == "garbage"
                    else json.dumps({"choices": [{"message": {"role": "assistant", "content": text}}]}).encode()
                )
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/v1"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    @property
    def requests(self) -> int:
        return len(self.bodies)

    def close(self) -> None:
        self.server.shutdown()
