"""Who may call the server: a bearer token from the environment; without one, only loopback hosts are served
(unless the operator says `--no-auth`)."""

from __future__ import annotations

import ipaddress
import os

TOKEN_VARIABLE = "EMBODIEDGPT_API_TOKEN"


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def server_token(host: str, no_auth: bool) -> str | None:
    """The bearer token from the environment; serving beyond loopback without one needs `no_auth`."""
    token = os.environ.get(TOKEN_VARIABLE) or None
    if token is None and not no_auth and not is_loopback(host):
        raise ValueError(f"serving on {host} without a token: set {TOKEN_VARIABLE} (or pass --no-auth)")
    return token
