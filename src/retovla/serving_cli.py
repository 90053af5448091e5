"""The `retovla serve` and `retovla robot-client` subcommands (the parsers and what they run)."""

from __future__ import annotations

import argparse

from .serving_auth import MAKE_TOKEN, read_pem, read_token
from .serving_wire import DEFAULT_MAX_MESSAGE_BYTES

MB = 1024 * 1024

SERVE_DESCRIPTION = f"""\
LeRobot's async-inference PolicyServer (gRPC, lerobot.async_inference) for plugin policies such as retovla
and for several robot clients at once: each client gets its own observation queue and replies; checkpoints
are loaded once and shared; inference is serialised.

Payloads travel as JSON + safetensors (LeRobot PR #3048's layout), checked against the features each client
declares and the policy it asks for; nothing received is unpickled. Clients connect with
`retovla robot-client` (LeRobot's RobotClient with that wire format). LeRobot's own RobotClient pickles, so it
needs --insecure-pickle on both sides, which is refused unless --host is loopback.

Off loopback a shared-secret token is required (--token-file, the same file on the robot), and TLS is
strongly advised (--tls-cert/--tls-key here, --tls-ca on the robot). Make a token with:
  {MAKE_TOKEN}
and a self-signed certificate for the server's address (e.g. 192.168.1.20) with:
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 365 \\
    -keyout server.key -out server.crt -subj /CN=policy-server -addext subjectAltName=IP:192.168.1.20
then copy token and server.crt (not server.key) to the robot.

  retovla serve --host 0.0.0.0 --port 8080 --token-file token --tls-cert server.crt --tls-key server.key
"""

CLIENT_DESCRIPTION = """\
LeRobot's RobotClient (lerobot.async_inference.robot_client: robot, control loop, action queue, aggregation)
with only its serialisation replaced by the safe wire format of `retovla serve`, plus the server's token and
TLS. LeRobot's own options go after `--`, unchanged:

  retovla robot-client --token-file token --tls-ca server.crt -- \\
    --robot.type=so100_follower --robot.port=/dev/ttyACM0 --robot.id=arm \\
    --robot.cameras="{ front: {type: opencv, index_or_path: 0, width: 640, height: 480, fps: 30}}" \\
    --server_address=192.168.1.20:8080 --policy_type=retovla --pretrained_name_or_path=CHECKPOINT \\
    --actions_per_chunk=50 --task="pick up the cube"

A chunk of actions that fails the checks (wrong width, NaN, not the wire format) stops the client.
"""


def add_serving_parsers(sub: argparse._SubParsersAction) -> None:
    """Adds `serve` and `robot-client` to the `retovla` subcommands."""
    raw = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser(
        "serve",
        help="serve checkpoints to robot clients over LeRobot's async-inference gRPC protocol (safe wire format)",
        description=SERVE_DESCRIPTION,
        formatter_class=raw,
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: 127.0.0.1, this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port (default: 8080; 0 picks a free one)")
    p.add_argument("--max-clients", type=int, default=16, help="clients served at once (default: 16)")
    p.add_argument("--workers", type=int, default=32, help="gRPC worker threads (default: 32)")
    p.add_argument("--token-file", help="file holding the shared secret every call must carry (required off loopback)")
    p.add_argument("--tls-cert", help="PEM certificate of this server (with --tls-key): clients must use TLS")
    p.add_argument("--tls-key", help="PEM private key of --tls-cert")
    p.add_argument(
        "--float32",
        action="store_true",
        help="cast each policy's weights to float32 when it is loaded (exact): a load_vlm_weights=true checkpoint "
        "keeps bfloat16 weights, several times slower on CPUs without bfloat16 instructions (AVX512-BF16/AMX)",
    )
    _add_common(p, "a client")
    p.set_defaults(func=serve_command)

    p = sub.add_parser(
        "robot-client",
        help="drive a robot from `retovla serve`: LeRobot's RobotClient speaking the safe wire format",
        description=CLIENT_DESCRIPTION,
        formatter_class=raw,
    )
    p.add_argument("--token-file", help="file holding the server's shared secret")
    p.add_argument("--tls-ca", help="PEM certificate the server's is checked against (its own, if self-signed)")
    _add_common(p, "the server")
    p.add_argument("lerobot_args", nargs=argparse.REMAINDER, help="-- then LeRobot's RobotClient options")
    p.set_defaults(func=robot_client_command)


def _add_common(p: argparse.ArgumentParser, sender: str) -> None:
    default = DEFAULT_MAX_MESSAGE_BYTES // MB
    p.add_argument(
        "--max-message-mb",
        type=float,
        default=default,
        help=f"largest payload accepted from {sender}, in MiB (default: {default}; one 512 px RGB camera is 0.75)",
    )
    p.add_argument(
        "--insecure-pickle",
        action="store_true",
        help="LeRobot's pickled protocol instead (runs code the other side sends): loopback only, for LeRobot's "
        "own RobotClient/PolicyServer",
    )


def serve_command(args: argparse.Namespace) -> None:
    """`retovla serve`: read the token and TLS files, start the server, wait for Ctrl-C."""
    from .serving import serve

    token = read_token(args.token_file) if args.token_file else None
    if bool(args.tls_cert) != bool(args.tls_key):
        raise ValueError("TLS needs both --tls-cert and --tls-key")
    tls = (read_pem(args.tls_cert, "--tls-cert"), read_pem(args.tls_key, "--tls-key")) if args.tls_cert else None
    server, servicer = serve(
        args.host,
        args.port,
        max_clients=args.max_clients,
        workers=args.workers,
        token=token,
        tls=tls,
        insecure_pickle=args.insecure_pickle,
        max_message_bytes=int(args.max_message_mb * MB),
        float32=args.float32,
    )
    wire = "pickled payloads, INSECURE" if args.insecure_pickle else "JSON + safetensors"
    extras = "".join([", token" if token else "", ", TLS" if tls else ""])
    print(f"policy server on {args.host}:{servicer.port} ({wire}{extras}); Ctrl-C stops it", flush=True)
    try:
        server.wait_for_termination()
    except KeyboardInterrupt:
        server.stop(grace=2)


def robot_client_command(args: argparse.Namespace) -> None:
    """`retovla robot-client`: LeRobot's client options after `--` (draccus), ours before."""
    lerobot_args = args.lerobot_args[1:] if args.lerobot_args[:1] == ["--"] else args.lerobot_args
    if not lerobot_args:
        raise ValueError("give LeRobot's RobotClient options after --, e.g. -- --robot.type=... (see --help)")
    import draccus
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    from .serving_client import run_robot_client  # imports LeRobot's robots, which registers their types

    register_third_party_plugins()
    token = read_token(args.token_file) if args.token_file else None
    tls_ca = read_pem(args.tls_ca, "--tls-ca") if args.tls_ca else None
    config = draccus.parse(RobotClientConfig, args=lerobot_args)
    run_robot_client(
        config,
        token=token,
        tls_ca=tls_ca,
        max_message_bytes=int(args.max_message_mb * MB),
        insecure_pickle=args.insecure_pickle,
    )
