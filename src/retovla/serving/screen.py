"""A clear refusal for every message LeRobot's codec refuses, instead of silence.

LeRobot 0.7's remote inference speaks MessagePack envelopes (`lerobot.transport.protocol.codec`): its
decoder builds only maps, lists, strings, numbers and explicitly typed tensor/RGB records, refuses
MessagePack extension types, and checks sizes, depths and counts before allocating. It never unpickles:
a pickle (any protocol) is "Malformed MessagePack envelope". Its `PolicyServer`, though, answers such a
message with nothing: a malformed query is dropped (the sender sees no reply at all) and a malformed
observation is only logged (the robot waits for its deadline).

`screen(payload, limits)` runs LeRobot's own decoder on a message first, with this server's size limit.
What it refuses gets a LeRobot ERROR envelope (code `malformed`) that says what was wrong, says so
plainly when the message is a pickle, and that nothing in it was run; it is correlated to the request
(instance, session, generation, request id) whenever the envelope's header itself decodes, so LeRobot's
`RemoteClient` raises it as a `ProtocolError`. Nothing is unpickled: a pickle is recognised by reading
its opcodes with `pickletools`, which only disassembles.
"""

from __future__ import annotations

import pickletools
from dataclasses import dataclass, replace

from lerobot.remote_inference.codec import CodecLimits, decode_message, encode_message
from lerobot.remote_inference.protocol import Envelope, ErrorCode, MessageType, ProtocolError
from lerobot.transport.protocol import peek_envelope

#: LeRobot's own codec bounds (32 MiB a message); this server's limit can only be lower.
LEROBOT_LIMITS = CodecLimits()
PICKLE_REFUSAL = (
    "refused: this is a Python pickle. LeRobot 0.7's remote inference speaks MessagePack envelopes and never "
    "unpickles; connect with `retovla robot-client` (LeRobot's lerobot-rollout --inference.type=remote) or "
    "LeRobot's RemoteClient"
)
NOTHING_RUN = "nothing in it was decoded as code or run"


def limits_for(max_message_bytes: int) -> CodecLimits:
    """LeRobot's codec limits with this server's message (and tensor) size limit."""
    if not 0 < max_message_bytes <= LEROBOT_LIMITS.max_payload_bytes:
        raise ValueError(
            f"the message limit must be between 1 byte and LeRobot's own {LEROBOT_LIMITS.max_payload_bytes} "
            f"bytes, not {max_message_bytes}"
        )
    tensor = min(max_message_bytes, LEROBOT_LIMITS.max_tensor_bytes)
    return replace(LEROBOT_LIMITS, max_payload_bytes=max_message_bytes, max_tensor_bytes=tensor)


def looks_like_pickle(payload: bytes) -> bool:
    """Whether `payload` is a pickle: protocol 2+ framing, or an opcode stream that parses to its final STOP."""
    if len(payload) >= 2 and payload[0] == 0x80 and 2 <= payload[1] <= 5:
        return True
    try:
        last = None
        for opcode, _, position in pickletools.genops(payload):  # disassembles; imports and runs nothing
            last = (opcode.name, position)
    except Exception:  # anything that is not an opcode stream
        return False
    return last == ("STOP", len(payload) - 1)


def explain(payload: bytes, error: ProtocolError, limits: CodecLimits) -> str:
    """Why `payload` was refused, for its sender."""
    if isinstance(payload, bytes) and len(payload) > limits.max_payload_bytes:
        return (
            f"refused: a message of {len(payload)} bytes, over this server's limit of {limits.max_payload_bytes} "
            f"bytes (retovla serve --max-message-mb); {NOTHING_RUN}"
        )
    if isinstance(payload, bytes) and looks_like_pickle(payload):
        return f"{PICKLE_REFUSAL}; {NOTHING_RUN}"
    return f"refused: malformed message ({error}); {NOTHING_RUN}"


def refusal(payload: bytes, error: ProtocolError, limits: CodecLimits) -> tuple[bytes, str]:
    """(the ERROR envelope answering `payload`, correlated to its header when that decodes; its message)."""
    try:
        header = peek_envelope(payload, LEROBOT_LIMITS)
    except Exception:  # no header to correlate with
        header = None
    code = error.code if error.code in (ErrorCode.MALFORMED, ErrorCode.PROTOCOL) else ErrorCode.MALFORMED
    message = explain(payload, error, limits)
    if header is None:
        reply = Envelope(MessageType.ERROR, body={"code": str(code), "message": message})
    else:
        reply = header.error(code, message)
    return encode_message(reply), message


@dataclass(frozen=True)
class Screened:
    """A message through LeRobot's decoder: its envelope, or the refusal to send back (bytes) and why."""

    envelope: Envelope | None = None
    refusal: bytes | None = None
    reason: str = ""


def screen(payload: bytes, limits: CodecLimits = LEROBOT_LIMITS) -> Screened:
    """`payload` decoded by LeRobot's codec within `limits`, or its refusal when the codec refuses it."""
    try:
        return Screened(envelope=decode_message(payload, limits))
    except ProtocolError as err:
        error = err
    except Exception as err:  # LeRobot's server catches ProtocolError only: never let one through
        error = ProtocolError(ErrorCode.MALFORMED, f"undecodable: {type(err).__name__}")
    answer, reason = refusal(payload, error, limits)
    return Screened(refusal=answer, reason=reason)
