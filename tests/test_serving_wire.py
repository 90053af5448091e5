"""What `retovla serve` receives (issue 18, on LeRobot 0.7's remote inference: issue 32): LeRobot's MessagePack
codec never unpickles, and `retovla.serving.screen` answers whatever that codec refuses (pickles, truncated,
flipped, oversized, mistyped or random bytes) with a refusal that LeRobot's own client decodes, correlated
to the request when its header is readable; nothing else ever comes out of it."""

import pickle

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lerobot.remote_inference.codec import RGBImage, decode_message, encode_message
from lerobot.remote_inference.protocol import Envelope, ErrorCode, MessageType, ProtocolError
from lerobot.transport import validate_reply

from retovla.serving.screen import LEROBOT_LIMITS, limits_for, looks_like_pickle, screen

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
IDS = {"instance_id": "i" * 32, "session_id": "s" * 32, "generation": 0, "request_id": "r" * 32}


def an_observation(seed: int = 0) -> Envelope:
    """An OBSERVATION as LeRobot's RemoteClient sends it (two RGB cameras, a state, the identity keys)."""
    rng = np.random.default_rng(seed)
    body = {
        "sequence": 1,
        "artifact_identity": "sha256:" + "0" * 64,
        "observation_id": "c0-0",
        "capture_time": 12.5,
        "task": "pick up the cube",
        "task_version": 0,
        "features": {
            "observation.state": rng.normal(size=4).astype(np.float32),
            "observation.images.cam0": RGBImage(rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)),
            "observation.images.cam1": RGBImage(rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)),
        },
        "delay": 0,
        "model_continuation": None,
        "canonical_continuation": None,
        "cursor": 0,
    }
    return Envelope(MessageType.OBSERVATION, **IDS, body=body)


ENCODED = {
    "observation": encode_message(an_observation()),
    "open": encode_message(Envelope(MessageType.OPEN, "i" * 32, request_id="o" * 32, body={"mode": "chunk"})),
    "describe": encode_message(Envelope(MessageType.DESCRIBE, request_id="d" * 32)),
}
KINDS = st.sampled_from(sorted(ENCODED))


class _Probe:
    """Unpickling this runs `touch <marker>` (what an attacker's payload would do instead)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os
        import shlex

        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


def same(a: Envelope, b: Envelope) -> bool:
    """Equal envelopes (arrays compared by value: the codec's encoding is deterministic)."""
    return encode_message(a) == encode_message(b)


def refused(payload: bytes, limits=LEROBOT_LIMITS) -> Envelope:
    """The refusal `screen` answers `payload` with, decoded by LeRobot's codec (checked to be one)."""
    screened = screen(payload, limits)
    assert screened.envelope is None and screened.refusal is not None
    reply = decode_message(screened.refusal)
    assert reply.message_type is MessageType.ERROR and reply.body["message"] == screened.reason
    assert ErrorCode(reply.body["code"]) in (ErrorCode.MALFORMED, ErrorCode.PROTOCOL)
    assert "nothing in it was decoded as code or run" in screened.reason
    return reply


def screened_or_refused(payload: bytes) -> None:
    """Whatever comes in: a LeRobot envelope to hand on, or a decodable refusal; never an exception."""
    screened = screen(payload)
    if screened.envelope is not None:
        assert screened.refusal is None and isinstance(screened.envelope, Envelope)
        assert same(screened.envelope, decode_message(payload))  # exactly what LeRobot's server will decode
    else:
        refused(payload)


# ---- pickles --------------------------------------------------------------------------------------


def test_the_probe_is_live(tmp_path):
    """The payload of the tests below does run code when unpickled (so their 'not run' means something)."""
    marker = tmp_path / "ran"
    pickle.loads(pickle.dumps(_Probe(marker)))
    assert marker.exists()


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_lerobots_codec_never_unpickles_and_the_refusal_says_pickle(protocol, tmp_path):
    marker = tmp_path / "ran"
    payload = pickle.dumps(_Probe(marker), protocol=protocol)
    with pytest.raises(ProtocolError) as err:
        decode_message(payload)
    assert err.value.code is ErrorCode.MALFORMED
    reply = refused(payload)
    assert (
        reply.body["message"].startswith("refused: this is a Python pickle")
        and "retovla robot-client" in reply.body["message"]
    )
    assert reply.request_id == "" and not marker.exists()  # no header to correlate with; nothing ran
    assert looks_like_pickle(payload)


def test_envelopes_are_never_taken_for_pickles():
    for payload in ENCODED.values():
        assert not looks_like_pickle(payload)
        assert screen(payload).envelope is not None


def test_msgpack_extension_types_are_refused():
    """Extension types are MessagePack's one way to carry an application object: LeRobot's codec refuses them."""
    payload = msgpack.packb({"version": 1, "x": msgpack.ExtType(1, b"\x80\x05code")}, use_bin_type=True)
    assert refused(payload).body["message"].startswith("refused: malformed message (Malformed MessagePack")


# ---- correlated refusals ------------------------------------------------------------------------------


def test_a_refusal_is_correlated_when_the_header_decodes_and_lerobots_client_raises_it():
    sent = an_observation()
    record = msgpack.unpackb(ENCODED["observation"], raw=False)
    state = record["body"]["features"]["observation.state"]
    state["data"] = np.array([0, np.nan, 0, 0], np.float32).tobytes()  # a NaN LeRobot's encoder would refuse
    reply = refused(msgpack.packb(record, use_bin_type=True))
    assert (reply.instance_id, reply.session_id, reply.request_id) == (
        sent.instance_id,
        sent.session_id,
        sent.request_id,
    )
    with pytest.raises(ProtocolError) as err:
        validate_reply(reply, sent, MessageType.ACTION)  # what LeRobot's RemoteClient does with a reply
    assert err.value.code is ErrorCode.MALFORMED and "non-finite" in str(err.value)


def test_oversized_messages_are_refused_naming_the_limit():
    limits = limits_for(4096)
    big = Envelope(
        MessageType.OBSERVATION, **IDS, body={"features": {"cam": RGBImage(np.zeros((64, 64, 3), np.uint8))}}
    )
    reply = refused(encode_message(big), limits)
    assert "over this server's limit of 4096 bytes (retovla serve --max-message-mb)" in reply.body["message"]
    assert reply.request_id == "r" * 32  # its header was readable within LeRobot's own limit
    with pytest.raises(ValueError, match="LeRobot's own 33554432"):
        limits_for(64 * 1024 * 1024)


def test_well_formed_envelopes_of_wrong_content_pass_to_lerobots_checks():
    """The screen judges the codec only: LeRobot's worker refuses wrong features itself (and says so)."""
    wrong = Envelope(MessageType.OBSERVATION, **IDS, body={"features": {"observation.state": np.zeros(9, np.float32)}})
    assert same(screen(encode_message(wrong)).envelope, wrong)


# ---- fuzzing --------------------------------------------------------------------------------------


@FUZZ
@given(data=st.binary(max_size=600))
def test_random_bytes_are_refused_or_decoded(data):
    screened_or_refused(data)


@FUZZ
@given(kind=KINDS, cut=st.floats(0, 1, exclude_max=True))
def test_truncated_messages_are_refused(kind, cut):
    data = ENCODED[kind]
    refused(data[: int(cut * len(data))])


@FUZZ
@given(kind=KINDS, flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1))
def test_flipped_bytes_are_refused_or_still_decode(kind, flips):
    data = bytearray(ENCODED[kind])
    for where, mask in flips:
        data[int(where * len(data))] ^= mask
    screened_or_refused(bytes(data))


VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.binary(max_size=16)
    | st.sampled_from(["tensor", "rgb", "__lerobot_type__", "float32", "observation", "little", [8, 8, 3]]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=4),
    max_leaves=12,
)


def paths(value, path=()):
    """Every place in a decoded MessagePack tree."""
    children = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in children:
        yield (*path, key)
        yield from paths(child, (*path, key))


@FUZZ
@given(kind=KINDS, data=st.data())
def test_any_field_replaced_removed_or_added_is_refused_or_still_decodes(kind, data):
    record = msgpack.unpackb(ENCODED[kind], raw=False)
    path = data.draw(st.sampled_from(list(paths(record))))
    parent = record
    for key in path[:-1]:
        parent = parent[key]
    action = data.draw(st.sampled_from(["replace", "remove", "add"]))
    if action == "replace":
        parent[path[-1]] = data.draw(VALUES)
    elif action == "remove":
        del parent[path[-1]]
    elif isinstance(parent, dict):
        parent[data.draw(st.text(max_size=12))] = data.draw(VALUES)
    else:
        parent.append(data.draw(VALUES))
    try:
        payload = msgpack.packb(record, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):  # not even MessagePack can spell it
        return
    screened_or_refused(payload)
