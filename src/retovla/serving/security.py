"""Who may talk to `retovla serve`: a shared-secret token, TLS, and the rule for leaving loopback.

LeRobot 0.7's remote inference runs over Zenoh, and Zenoh has both mechanisms itself; LeRobot leaves
them to a Zenoh configuration file (`ZenohConfig.config_file`, the client's `--inference.zenoh_config_path`).
This module only writes that file from the options of `retovla serve` / `retovla robot-client`:

- Token (`--token-file`, the same file on both machines): Zenoh's user/password authentication
  (`transport/auth/usrpwd`), user `retovla`, the token as password. A peer without it, or with another one,
  is refused while its connection is set up, before any message it sends reaches the policy server.
- TLS (`--tls-cert/--tls-key` on the server, `--tls-ca` on the robot): Zenoh's `tls/` endpoints
  (`transport/link/tls`). The server's certificate must be an end-entity one (`basicConstraints=CA:FALSE`,
  see `make_self_signed_certificate`): Zenoh's TLS library refuses a certificate marked as an authority.
- A server bound to anything but loopback needs the token.

The files (they hold the token) go to a private temporary folder, removed when the server or client ends.
"""

from __future__ import annotations

import ipaddress
import json
import os
import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

TOKEN_USER = "retovla"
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


def endpoint(host: str, port: int, tls: bool = False) -> str:
    """The Zenoh endpoint of HOST:PORT: `tcp/127.0.0.1:7447`, `tls/[::1]:7447`, ..."""
    host = host.strip("[]")
    if ":" in host:
        host = f"[{host}]"
    return f"{'tls' if tls else 'tcp'}/{host}:{port}"


def host_of(zenoh_endpoint: str) -> str:
    """`tcp/HOST:PORT` (or `tls/[IPv6]:PORT#...`) -> HOST."""
    address = zenoh_endpoint.split("/", 1)[-1].split("#", 1)[0]
    return address.rsplit(":", 1)[0].strip("[]") if ":" in address else address


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` now (Zenoh does not report the port it picks for port 0)."""
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    with socket.socket(family) as s:
        s.bind((host.strip("[]"), 0))
        return s.getsockname()[1]


def read_token(path: str | Path) -> str:
    """The shared secret in `path` (surrounding whitespace dropped); refused when missing or short."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"token file {path} not found; make one with: {MAKE_TOKEN}")
    token = path.read_text().strip()
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() or c in ":\"'\\" for c in token):
        raise ValueError(
            f"token file {path}: the token must be one word of at least {MIN_TOKEN_CHARS} characters "
            f"(no quotes, colons or backslashes); make one with: {MAKE_TOKEN}"
        )
    return token


def read_pem(path: str | Path, what: str) -> Path:
    """`path`, checked to be a PEM file (`what` names the option in errors)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} not found")
    if b"-----BEGIN" not in path.read_bytes():
        raise ValueError(f"{what} {path} is not PEM (it should start with -----BEGIN ...)")
    return path.resolve()


def exposure_warnings(host: str, token: str | None, tls: bool, side: str = "server") -> list[str]:
    """Refuse the unsafe combination (ValueError saying what to do); return warnings for the risky ones.

    `host`: the server's bind address (side "server") or the address the client connects to ("client").
    """
    make = f"give --token-file FILE, a shared secret that both sides hold. Make one with:\n  {MAKE_TOKEN}"
    if not is_loopback(host) and token is None and side == "server":
        raise ValueError(f"{host} is reachable from other machines: {make}")
    warnings = []
    if not is_loopback(host) and token is None:
        warnings.append(f"no token for {host}: a `retovla serve` off loopback refuses peers without one; {make}")
    if not is_loopback(host) and not tls:
        warnings.append(
            f"{host} without TLS: observations and actions travel in clear; add --tls-cert/--tls-key (server) "
            "and --tls-ca (robot)"
        )
    return warnings


@dataclass
class ZenohSecurity:
    """A private folder holding the Zenoh configuration file of one side (token and TLS); `close()` removes it."""

    folder: Path

    @property
    def config_file(self) -> Path:
        return self.folder / "zenoh.json5"

    def close(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def write_zenoh_security(
    side: str,
    token: str | None = None,
    tls_cert: Path | None = None,
    tls_key: Path | None = None,
    tls_ca: Path | None = None,
) -> ZenohSecurity | None:
    """The Zenoh configuration of a "server" (`tls_cert`/`tls_key`) or a "client" (`tls_ca`); None without any.

    With a token, the server gets a user/password dictionary (one line, `retovla:<token>`) and both sides the
    credentials. The endpoints themselves are LeRobot's (`ZenohConfig`): it keeps these settings and sets the
    topology (explicit endpoints, no multicast scouting, no shared memory).
    """
    if token is None and tls_cert is None and tls_ca is None:
        return None
    if side not in ("server", "client"):
        raise ValueError(f"side must be 'server' or 'client', not {side!r}")
    if (tls_cert is None) != (tls_key is None):
        raise ValueError("TLS needs both --tls-cert and --tls-key")
    security = ZenohSecurity(Path(tempfile.mkdtemp(prefix="retovla-zenoh-")))
    os.chmod(security.folder, 0o700)
    transport: dict = {}
    if token is not None:
        usrpwd = {"user": TOKEN_USER, "password": token}
        if side == "server":  # the listening side checks peers against a dictionary
            dictionary = security.folder / "users.txt"
            _write_private(dictionary, f"{TOKEN_USER}:{token}\n")
            usrpwd["dictionary_file"] = str(dictionary)
        transport["auth"] = {"usrpwd": usrpwd}
    tls: dict = {}
    if tls_cert is not None:
        tls |= {"listen_certificate": str(tls_cert), "listen_private_key": str(tls_key)}
    if tls_ca is not None:
        tls["root_ca_certificate"] = str(tls_ca)
    if tls:
        transport["link"] = {"tls": tls}
    _write_private(security.config_file, json.dumps({"transport": transport}, indent=2))
    return security


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def make_self_signed_certificate(
    folder: str | Path, hosts: tuple[str, ...] = ("127.0.0.1", "localhost")
) -> tuple[Path, Path]:
    """(cert path, key path) of a self-signed end-entity certificate for `hosts`, made with `openssl`.

    For a real setup, the same command with the server's address (`retovla serve --help`), or a certificate
    from your authority.
    """
    folder = Path(folder)
    cert, key = folder / "server.crt", folder / "server.key"
    names = ",".join(f"IP:{h}" if _is_ip(h) else f"DNS:{h}" for h in hosts)
    command = ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    command += ["-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", f"/CN={hosts[0]}"]
    command += ["-addext", f"subjectAltName={names}", "-addext", "basicConstraints=critical,CA:FALSE"]
    subprocess.run(command, check=True, capture_output=True, timeout=60)
    return cert, key


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True
