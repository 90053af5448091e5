"""`retovla robot-client`: LeRobot 0.7's `lerobot-rollout --inference.type=remote`, with the token and TLS.

LeRobot's robot side of remote inference is its rollout (robot, control loop, chunk playback, recording
strategies, `RemoteInferenceEngine` over `RemoteClient`); it takes its Zenoh security settings from a file
(`--inference.zenoh_config_path`). This command writes that file from `--token-file`/`--tls-ca`
(`security.write_zenoh_security`), fills in the remote-inference options of `retovla serve`'s defaults
that were not given (`--inference.type=remote`, `--inference.endpoint` from `--server`, `--inference.deployment`,
`--inference.semantics`), and runs LeRobot's rollout with them unchanged. Nothing of LeRobot's is patched.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from .security import endpoint, exposure_warnings, host_of, write_zenoh_security

ENDPOINT = "--inference.endpoint"
ZENOH_FILE = "--inference.zenoh_config_path"


def _given(args: list[str]) -> dict[str, str]:
    """{--option: value} of `--option=value` and `--option value` arguments (draccus takes both)."""
    given = {}
    for i, arg in enumerate(args):
        if not arg.startswith("--"):
            continue
        if "=" in arg:
            key, value = arg.split("=", 1)
        else:
            key, value = arg, args[i + 1] if i + 1 < len(args) and not args[i + 1].startswith("--") else ""
        given[key] = value
    return given


def rollout_args(
    lerobot_args: list[str],
    server: str = "127.0.0.1:7447",
    deployment: str = "retovla",
    semantics: str = "retovla",
    tls: bool = False,
    security_file: str | Path | None = None,
) -> list[str]:
    """LeRobot's rollout arguments: the remote-inference ones not in `lerobot_args` first, then `lerobot_args`."""
    given = _given(lerobot_args)
    if given.get("--inference.type", "remote") != "remote":
        raise ValueError(f"--inference.type={given['--inference.type']}: robot-client runs remote inference only")
    if "--policy.path" in given:
        raise ValueError("--policy.path: the policy runs on the server (`retovla serve CHECKPOINT`); drop it here")
    host, _, port = server.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--server {server!r}: expected HOST:PORT, e.g. 192.168.1.20:7447")
    target = given.get(ENDPOINT, endpoint(host, int(port), tls))
    if tls and not target.startswith("tls/"):
        raise ValueError(f"--tls-ca with {ENDPOINT}={target}: TLS needs a tls/HOST:PORT endpoint")
    defaults = {
        "--inference.type": "remote",
        ENDPOINT: target,
        "--inference.deployment": deployment,
        "--inference.semantics": semantics,
    }
    if security_file is not None:
        if ZENOH_FILE in given:
            raise ValueError(f"{ZENOH_FILE} and --token-file/--tls-ca: give one or the other")
        defaults[ZENOH_FILE] = str(security_file)
    return [f"{k}={v}" for k, v in defaults.items() if k not in given] + list(lerobot_args)


def run_robot_client(
    lerobot_args: list[str],
    server: str = "127.0.0.1:7447",
    deployment: str = "retovla",
    semantics: str = "retovla",
    token: str | None = None,
    tls_ca: Path | None = None,
) -> None:
    """Run LeRobot's `lerobot-rollout` with `rollout_args(...)`, the token and TLS authority in a private file."""
    security = write_zenoh_security("client", token=token, tls_ca=tls_ca)
    try:
        file = None if security is None else security.config_file
        args = rollout_args(lerobot_args, server, deployment, semantics, tls=tls_ca is not None, security_file=file)
        for warning in exposure_warnings(host_of(_given(args)[ENDPOINT]), token, tls_ca is not None, side="client"):
            logging.getLogger(__name__).warning(warning)
        # heavy (LeRobot's rollout script and its robot stack): loaded when a robot runs
        from lerobot.remote_inference import AdmissionDeniedError
        from lerobot.scripts import lerobot_rollout

        sys.argv = ["lerobot-rollout", *args]
        try:
            lerobot_rollout.main()
        except AdmissionDeniedError as err:  # LeRobot's text is generic; the server's diagnostic says which
            raise RuntimeError(f"{err} The server says: {err.diagnostic}") from err
        except ConnectionError as err:
            raise RuntimeError(
                f"{err}\nA `retovla serve` with a token refuses robots without it (--token-file, the server's file) "
                "and a TLS server robots without --tls-ca; `retovla serve --help` says how it was started."
            ) from err
    finally:
        if security is not None:
            security.close()
