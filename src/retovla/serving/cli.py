"""The `retovla serve` and `retovla robot-client` subcommands (the parsers and what they run)."""

from __future__ import annotations

import argparse
import signal
import threading

from .client import run_robot_client
from .security import MAKE_TOKEN, read_pem, read_token

MB = 1024 * 1024
DEFAULT_MESSAGE_MB = 16

SERVE_DESCRIPTION = f"""\
Serve CHECKPOINT (a LeRobot policy folder: retovla, a plugin, or smolvla; other LeRobot types with
--max-clients 1) to robots through LeRobot 0.7's remote inference: its policy server
(lerobot.remote_inference: load_deployment, SessionWorker, PolicyServer) over Zenoh, with its MessagePack
codec, which never unpickles. The checkpoint is the operator's choice; robots cannot ask for another.

LeRobot's server serves one robot at a time (one exclusive session; a second robot is refused as BUSY). This
one runs --max-clients of LeRobot's sessions side by side on one port: the model is loaded once, each robot
has its own session and processors, and model calls are serialised in arrival order (a robot's
--action-deadline includes waiting for the others). A robot that arrives when all sessions are taken is
refused at admission with a BUSY reply saying the server is full; a robot gone without closing its session
(crashed, unplugged) frees it after --idle-timeout seconds. Each idle session costs about 1.5% of a core.

The deployment declares the checkpoint's state and cameras (RGB, at the checkpoint's size unless --camera
gives the robot's) and its action; names for their components come from --state-names/--action-names or the
training dataset's meta/info.json. LeRobot's rollout needs the action names to match the robot's motors.

Messages LeRobot's codec refuses (a pickle, anything malformed or over --max-message-mb) are answered with
an error saying why, not dropped in silence. Off loopback a shared-secret token is required (--token-file, the
same file on the robot): Zenoh's user/password authentication, checked while a robot connects. TLS is
strongly advised (--tls-cert/--tls-key here, --tls-ca on the robot). Make a token with:
  {MAKE_TOKEN}
and a self-signed certificate for the server's address (e.g. 192.168.1.20) with:
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 365 \\
    -keyout server.key -out server.crt -subj /CN=policy-server -addext subjectAltName=IP:192.168.1.20 \\
    -addext basicConstraints=critical,CA:FALSE
then copy token and server.crt (not server.key) to the robot.

  retovla serve CHECKPOINT --host 0.0.0.0 --token-file token --tls-cert server.crt --tls-key server.key \\
    --camera front=480x640 --action-names shoulder_pan.pos,shoulder_lift.pos,elbow_flex.pos,...
"""

CLIENT_DESCRIPTION = """\
Drive a robot from `retovla serve`: LeRobot's lerobot-rollout with --inference.type=remote (its robot, control
loop, chunk playback and recording strategies; LeRobot's RemoteClient), given the server's token and TLS
authority through a Zenoh configuration file. LeRobot's rollout options go after `--`, unchanged; the
--inference.* options this command fills in (type, endpoint from --server, deployment, semantics) can be
given there instead:

  retovla robot-client --server 192.168.1.20:7447 --token-file token --tls-ca server.crt -- \\
    --robot.type=so100_follower --robot.port=/dev/ttyACM0 --robot.id=arm \\
    --robot.cameras="{ front: {type: opencv, index_or_path: 0, width: 640, height: 480, fps: 30}}" \\
    --strategy.type=base --task="pick up the cube" --fps=30

The robot's cameras, motors and --fps must match what the server declares (LeRobot checks them at admission
and says which differs). When all of the server's sessions are taken, the robot is refused (BUSY) and the
rollout ends; start it again later.
"""


def add_serving_parsers(sub: argparse._SubParsersAction) -> None:
    """Adds `serve` and `robot-client` to the `retovla` subcommands."""
    raw = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser(
        "serve",
        help="serve a checkpoint to robots through LeRobot 0.7's remote inference (Zenoh), several at once",
        description=SERVE_DESCRIPTION,
        formatter_class=raw,
    )
    p.add_argument("checkpoint", help="the policy folder (pretrained_model) to serve")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: 127.0.0.1, this machine only)")
    p.add_argument("--port", type=int, default=7447, help="port (default: 7447, Zenoh's; 0 picks a free one)")
    p.add_argument("--max-clients", type=int, default=4, help="robots served at once (default: 4; 1 is LeRobot's)")
    p.add_argument("--deployment", default="retovla", help="the deployment's name robots ask for (default: retovla)")
    p.add_argument(
        "--semantics",
        default="retovla",
        help="the robot/action convention robots must declare the same (default: retovla)",
    )
    p.add_argument("--device", default=None, help="torch device of the policy (default: cuda if available, else cpu)")
    p.add_argument("--fps", type=float, default=30.0, help="the policy's action rate; robots' --fps (default: 30)")
    p.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="NAME=HxW",
        help="a camera's size as the robot sends it, e.g. front=480x640 (default: the checkpoint's); repeatable",
    )
    p.add_argument("--state-names", help="comma-separated names of the state's components, in order")
    p.add_argument("--action-names", help="comma-separated names of the action's components (the robot's motors)")
    p.add_argument("--n-action-steps", type=int, help="actions a chunk plays (default: the checkpoint's)")
    p.add_argument(
        "--action-deadline",
        type=float,
        default=5.0,
        help="seconds for one chunk, waiting for other robots included (default: 5; LeRobot faults the session)",
    )
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=10.0,
        help="seconds before the session of a robot that is gone without closing it is freed (default: 10)",
    )
    p.add_argument("--token-file", help="file holding the shared secret robots must hold (required off loopback)")
    p.add_argument("--tls-cert", help="PEM certificate of this server (with --tls-key): robots must use TLS")
    p.add_argument("--tls-key", help="PEM private key of --tls-cert")
    p.add_argument(
        "--max-message-mb",
        type=float,
        default=DEFAULT_MESSAGE_MB,
        help=f"largest message accepted from a robot, in MiB (default: {DEFAULT_MESSAGE_MB}, at most LeRobot's 32; "
        "one raw 640x480 RGB camera is 0.9)",
    )
    p.add_argument(
        "--float32",
        action="store_true",
        help="cast the policy's weights to float32 after LeRobot's load and warm-up (exact): a load_vlm_weights=true "
        "checkpoint keeps bfloat16 weights, several times slower on CPUs without bfloat16 instructions",
    )
    p.set_defaults(func=serve_command)

    p = sub.add_parser(
        "robot-client",
        help="drive a robot from `retovla serve`: LeRobot's lerobot-rollout --inference.type=remote, token and TLS",
        description=CLIENT_DESCRIPTION,
        formatter_class=raw,
    )
    p.add_argument("--server", default="127.0.0.1:7447", help="HOST:PORT of `retovla serve` (default: 127.0.0.1:7447)")
    p.add_argument("--deployment", default="retovla", help="the server's --deployment (default: retovla)")
    p.add_argument("--semantics", default="retovla", help="the server's --semantics (default: retovla)")
    p.add_argument("--token-file", help="file holding the server's shared secret")
    p.add_argument("--tls-ca", help="PEM certificate the server's is checked against (its own, if self-signed)")
    p.add_argument("lerobot_args", nargs=argparse.REMAINDER, help="-- then LeRobot's lerobot-rollout options")
    p.set_defaults(func=robot_client_command)


def _names(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(n.strip() for n in text.split(",") if n.strip())


def serve_command(args: argparse.Namespace) -> None:
    """`retovla serve`: read the token and TLS files, load and serve the checkpoint until Ctrl-C."""
    # heavy (LeRobot's remote inference, torch): loaded when a server starts, not for the parser
    from .contract import parse_camera
    from .server import serve

    token = read_token(args.token_file) if args.token_file else None
    if bool(args.tls_cert) != bool(args.tls_key):
        raise ValueError("TLS needs both --tls-cert and --tls-key")
    tls = (read_pem(args.tls_cert, "--tls-cert"), read_pem(args.tls_key, "--tls-key")) if args.tls_cert else None
    if args.device is None:
        import torch  # heavy: torch, loaded when a server starts

        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    server = serve(
        args.checkpoint,
        args.host,
        args.port,
        max_clients=args.max_clients,
        token=token,
        tls=tls,
        max_message_bytes=int(args.max_message_mb * MB),
        float32=args.float32,
        deployment=args.deployment,
        semantics=args.semantics,
        device=args.device,
        fps=args.fps,
        cameras=dict(parse_camera(c) for c in args.camera),
        state_names=_names(args.state_names),
        action_names=_names(args.action_names),
        n_action_steps=args.n_action_steps,
        action_deadline_s=args.action_deadline,
        idle_timeout_s=args.idle_timeout,
    )
    extras = "".join([", token" if token else "", ", TLS" if tls else ""])
    print(
        f"retovla serve: deployment {args.deployment!r} on {server.endpoint} ({args.max_clients} session(s){extras}); "
        "Ctrl-C stops it",
        flush=True,
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


def robot_client_command(args: argparse.Namespace) -> None:
    """`retovla robot-client`: LeRobot's rollout options after `--`, ours before."""
    lerobot_args = args.lerobot_args[1:] if args.lerobot_args[:1] == ["--"] else args.lerobot_args
    if not lerobot_args:
        raise ValueError("give LeRobot's lerobot-rollout options after --, e.g. -- --robot.type=... (see --help)")
    run_robot_client(
        lerobot_args,
        server=args.server,
        deployment=args.deployment,
        semantics=args.semantics,
        token=read_token(args.token_file) if args.token_file else None,
        tls_ca=read_pem(args.tls_ca, "--tls-ca") if args.tls_ca else None,
    )
