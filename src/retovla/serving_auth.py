"""Who may talk to `retovla serve`: a shared-secret token, TLS, and the rules for leaving loopback.

- Token: a secret in a file on both machines (`--token-file`). The client sends it as gRPC metadata
  (`authorization: Bearer <token>`) on every call; the server compares it in constant time
  (`hmac.compare_digest`) in an interceptor, before the handler runs, so a call without it is refused
  (UNAUTHENTICATED) before any of its payload is read.
- TLS: the server's certificate and key (`--tls-cert/--tls-key`); the client trusts the certificate
  authority that signed it (`--tls-ca`; for a self-signed certificate, the certificate itself).
- A server bound to anything but loopback needs a token, and the pickled protocol (`--insecure-pickle`)
  is refused unless both ends are on loopback.
"""

from __future__ import annotations

import collections
import hmac
import ipaddress
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc

TOKEN_HEADER = "authorization"
MIN_TOKEN_CHARS = 16
MAKE_TOKEN = 'python -c "import secrets; print(secrets.token_hex(32))" > token && chmod 600 token'


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 or localhost (a host name other than localhost counts as reachable)."""
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_of(address: str) -> str:
    """'HOST:PORT' or '[IPv6]:PORT' -> HOST."""
    return address.rsplit(":", 1)[0].strip("[]") if ":" in address else address


def read_token(path: str | Path) -> str:
    """The shared secret in `path` (surrounding whitespace dropped); refused when missing or short."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"token file {path} not found; make one with: {MAKE_TOKEN}")
    token = path.read_text().strip()
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token):
        raise ValueError(
            f"token file {path}: the token must be one word of at least {MIN_TOKEN_CHARS} characters; "
            f"make one with: {MAKE_TOKEN}"
        )
    return token


def read_pem(path: str | Path, what: str) -> bytes:
    """The PEM file at `path` (`what` names the option in errors)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} not found")
    data = path.read_bytes()
    if b"-----BEGIN" not in data:
        raise ValueError(f"{what} {path} is not PEM (it should start with -----BEGIN ...)")
    return data


def exposure_warnings(
    host: str, token: str | None, tls: bool, insecure_pickle: bool, side: str = "server"
) -> list[str]:
    """Refuse the unsafe combinations (ValueError saying what to do); return warnings for the risky ones.

    `host`: the server's bind address (side "server") or the address the client connects to ("client").
    """
    if insecure_pickle and not is_loopback(host):
        raise ValueError(
            f"--insecure-pickle with {host}: the pickled protocol runs whatever code the other side sends, so it "
            "is refused off loopback. Drop --insecure-pickle (both sides then speak JSON + safetensors: use "
            "`retovla robot-client`), or use 127.0.0.1 on both sides."
        )
    make = f"give --token-file FILE, a shared secret that both sides hold. Make one with:\n  {MAKE_TOKEN}"
    if not is_loopback(host) and token is None and side == "server":
        raise ValueError(f"{host} is reachable from other machines: {make}")
    warnings = []
    if not is_loopback(host) and token is None:
        warnings.append(f"no token for {host}: a server off loopback refuses calls without one; {make}")
    if insecure_pickle:
        warnings.append("INSECURE: --insecure-pickle unpickles network data (LeRobot's protocol); loopback only")
    if not is_loopback(host) and not tls:
        warnings.append(
            f"{host} without TLS: the token, observations and actions travel in clear; add --tls-cert/--tls-key "
            "(server) and --tls-ca (client)"
        )
    return warnings


# ---- server -------------------------------------------------------------------------------------------


class TokenInterceptor(grpc.ServerInterceptor):
    """Refuses (UNAUTHENTICATED) any call whose metadata lacks the right `authorization: Bearer <token>`."""

    def __init__(self, token: str):
        self._expected = f"Bearer {token}".encode()

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        sent = dict(handler_call_details.invocation_metadata).get(TOKEN_HEADER)
        if sent is not None and hmac.compare_digest(str(sent).encode(), self._expected):
            return continuation(handler_call_details)
        if sent is None:
            problem = "no token: this server needs one (give the client --token-file with the server's token)"
        else:
            problem = "wrong token (the client's --token-file must hold the server's token)"
        return _refusal(continuation(handler_call_details), problem)


def _refusal(handler: grpc.RpcMethodHandler | None, problem: str) -> grpc.RpcMethodHandler | None:
    """A handler of the same kind that aborts at once; its request is never deserialised nor read."""
    if handler is None:
        return None

    def refuse(request_or_iterator, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, problem)

    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(refuse)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(refuse)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(refuse)
    return grpc.unary_unary_rpc_method_handler(refuse)


def server_credentials(cert: bytes, key: bytes) -> grpc.ServerCredentials:
    """TLS credentials of the server from its PEM certificate and key."""
    return grpc.ssl_server_credentials([(key, cert)])


# ---- client -------------------------------------------------------------------------------------------


class _CallDetails(
    collections.namedtuple("_CallDetails", ("method", "timeout", "metadata", "credentials", "wait_for_ready")),
    grpc.ClientCallDetails,
):
    pass


class TokenCallInterceptor(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds `authorization: Bearer <token>` to every call of a channel."""

    def __init__(self, token: str):
        self._header = (TOKEN_HEADER, f"Bearer {token}")

    def _details(self, details: grpc.ClientCallDetails) -> _CallDetails:
        metadata = [*(details.metadata or ()), self._header]
        return _CallDetails(details.method, details.timeout, metadata, details.credentials, details.wait_for_ready)

    def intercept_unary_unary(self, continuation: Callable, client_call_details: grpc.ClientCallDetails, request: Any):
        return continuation(self._details(client_call_details), request)

    def intercept_unary_stream(self, continuation: Callable, client_call_details: grpc.ClientCallDetails, request: Any):
        return continuation(self._details(client_call_details), request)

    def intercept_stream_unary(
        self, continuation: Callable, client_call_details: grpc.ClientCallDetails, request_iterator: Iterator
    ):
        return continuation(self._details(client_call_details), request_iterator)

    def intercept_stream_stream(
        self, continuation: Callable, client_call_details: grpc.ClientCallDetails, request_iterator: Iterator
    ):
        return continuation(self._details(client_call_details), request_iterator)


def client_channel(
    address: str, token: str | None = None, tls_ca: bytes | None = None, options: list | tuple = ()
) -> grpc.Channel:
    """A channel to `address` ('HOST:PORT'): TLS when `tls_ca` is given, the token on every call when given."""
    if tls_ca is not None:
        channel = grpc.secure_channel(address, grpc.ssl_channel_credentials(root_certificates=tls_ca), list(options))
    else:
        channel = grpc.insecure_channel(address, list(options))
    return grpc.intercept_channel(channel, TokenCallInterceptor(token)) if token is not None else channel


def make_self_signed_certificate(
    folder: str | Path, hosts: tuple[str, ...] = ("127.0.0.1", "localhost")
) -> tuple[Path, Path]:
    """(cert path, key path) of a self-signed certificate for `hosts`, made with `openssl` (tests, benchmarks).

    For a real setup, the README's openssl command with the server's address, or a certificate from your CA.
    """
    folder = Path(folder)
    cert, key = folder / "server.crt", folder / "server.key"
    names = ",".join(f"IP:{h}" if _is_ip(h) else f"DNS:{h}" for h in hosts)
    command = ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    command += ["-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", f"/CN={hosts[0]}"]
    command += ["-addext", f"subjectAltName={names}"]
    subprocess.run(command, check=True, capture_output=True, timeout=60)
    return cert, key


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True
