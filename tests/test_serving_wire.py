"""The safe wire format of `retovla serve` (issue 18): round trips, and decoders that, fuzzed with truncated,
oversized, mislabelled, NaN, mistyped, misshapen, extra-key, missing-key and random payloads, only ever
raise `WireError` naming a field, or return something that conforms to the declared features."""

import copy
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.configs import FeatureType, PolicyFeature
from safetensors.torch import save as save_tensors

from retovla.serving_wire import (
    ObservationSchema,
    WireError,
    check_setup_against_policy,
    decode_actions,
    decode_observation,
    decode_policy_setup,
    encode_actions,
    encode_observation,
    encode_policy_setup,
    unpack,
)

LIMIT = 1024 * 1024
JOINTS = ("shoulder.pos", "elbow.pos", "gripper.pos")
CAMERAS = {"front": (6, 8, 3), "wrist": (4, 4, 1)}
SCHEMA = ObservationSchema(JOINTS, CAMERAS)
ACTION_DIM = 4
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (3,), "names": list(JOINTS)},
    **{
        f"observation.images.{name}": {
            "dtype": "image",
            "shape": shape,
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": shape[2] == 1},
        }
        for name, shape in CAMERAS.items()
    },
}
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def a_setup() -> RemotePolicyConfig:
    return RemotePolicyConfig("retovla", "/ckpt/pretrained_model", copy.deepcopy(FEATURES), 5, "cpu", {})


def an_observation(seed: int = 0) -> TimedObservation:
    rng = np.random.default_rng(seed)
    raw = {name: float(rng.normal()) for name in JOINTS}
    raw |= {name: rng.integers(0, 256, shape, dtype=np.uint8) for name, shape in CAMERAS.items()}
    raw["task"] = "pick up the cube"
    return TimedObservation(timestamp=1700000000.25, timestep=12, observation=raw, must_go=True)


def a_chunk(n: int = 5) -> list[TimedAction]:
    rows = torch.randn(n, ACTION_DIM, generator=torch.Generator().manual_seed(0))
    return [TimedAction(timestamp=10.0 + i / 30, timestep=12 + i, action=row) for i, row in enumerate(rows)]


ENCODED = {
    "setup": encode_policy_setup(a_setup()),
    "observation": encode_observation(an_observation()),
    "actions": encode_actions(a_chunk()),
}
DECODERS = {
    "setup": lambda data: decode_policy_setup(data, LIMIT),
    "observation": lambda data: decode_observation(data, SCHEMA, LIMIT),
    "actions": lambda data: decode_actions(data, LIMIT, ACTION_DIM),
}
KINDS = st.sampled_from(sorted(DECODERS))


def conforms(kind: str, value) -> None:
    """What a decoder returns holds exactly what was declared, with the declared types."""
    if kind == "setup":
        assert isinstance(value, RemotePolicyConfig) and isinstance(value.pretrained_name_or_path, str)
        assert set(value.lerobot_features) <= set(FEATURES) | {"observation.state"}
        assert value.actions_per_chunk >= 1 and isinstance(value.rename_map, dict)
    elif kind == "observation":
        assert isinstance(value, TimedObservation) and math.isfinite(value.timestamp)
        raw = value.get_observation()
        assert set(raw) - {"task"} == set(JOINTS) | set(CAMERAS)
        assert all(type(raw[j]) is float and math.isfinite(raw[j]) for j in JOINTS)
        assert all(raw[c].dtype in (np.uint8, torch.uint8) and tuple(raw[c].shape) == CAMERAS[c] for c in CAMERAS)
    else:
        assert value and all(isinstance(a, TimedAction) and a.get_action().shape == (ACTION_DIM,) for a in value)
        assert all(bool(torch.isfinite(a.get_action()).all()) for a in value)


def decode_or_refuse(kind: str, data: bytes):
    """The decoder's result (checked to conform), or None when it refused with a WireError."""
    try:
        value = DECODERS[kind](data)
    except WireError as err:
        assert err.field and str(err).startswith(err.field + ": ")
        return None
    conforms(kind, value)
    return value


def raw_pack(meta, tensors=None) -> bytes:
    """Like the encoder, minus its strictness: NaN and anything else JSON can spell get through."""
    text = json.dumps(meta).encode()
    return len(text).to_bytes(4, "big") + text + (save_tensors(tensors) if tensors else b"")


def refusal(kind: str, data: bytes) -> str:
    with pytest.raises(WireError) as err:
        DECODERS[kind](data)
    return str(err.value)


# ---- round trips and named refusals ---------------------------------------------------------------


def test_round_trips_keep_every_value():
    spec = decode_policy_setup(ENCODED["setup"])
    assert spec.lerobot_features["observation.images.wrist"]["shape"] == (4, 4, 1)
    assert spec.lerobot_features["observation.state"]["names"] == list(JOINTS) and spec.actions_per_chunk == 5
    sent, got = an_observation(), decode_observation(ENCODED["observation"], SCHEMA)
    assert (got.timestamp, got.timestep, got.must_go) == (sent.timestamp, sent.timestep, True)
    for key, value in sent.get_observation().items():
        received = got.get_observation()[key]
        assert np.array_equal(received, value) if isinstance(value, np.ndarray) else received == value
    chunk = decode_actions(ENCODED["actions"], action_dim=ACTION_DIM)
    assert [a.timestep for a in chunk] == [a.timestep for a in a_chunk()]
    assert all(torch.equal(a.action, b.action) for a, b in zip(chunk, a_chunk(), strict=True))


def test_refusals_name_the_field():
    meta, tensors = unpack(ENCODED["observation"], "x", LIMIT)
    scalars = meta["scalar_data"]
    nan_state = {**meta, "scalar_data": {**scalars, "elbow.pos": float("nan")}}
    assert refusal("observation", raw_pack(nan_state, tensors)).startswith("Observation.data JSON: not valid JSON")
    big = {**meta, "scalar_data": {**scalars, "elbow.pos": 10**400}}
    refused = refusal("observation", raw_pack(big, tensors))
    assert refused.startswith("TimedObservation.scalar_data['elbow.pos']: 1000") and refused.endswith("is not finite")
    extra = {**meta, "scalar_data": {**scalars, "wrist.torque": 1.0}}
    assert refusal("observation", raw_pack(extra, tensors)).startswith("TimedObservation.scalar_data['wrist.torque']")
    missing = {**meta, "scalar_data": {k: v for k, v in scalars.items() if k != "gripper.pos"}}
    assert refusal("observation", raw_pack(missing, tensors)) == "TimedObservation.scalar_data['gripper.pos']: missing"
    as_float = {**tensors, "front": tensors["front"].float()}
    assert refusal("observation", raw_pack(meta, as_float)).startswith(
        "TimedObservation safetensors['front']: dtype torch.float32"
    )
    no_wrist = {k: v for k, v in tensors.items() if k != "wrist"}
    assert (
        refusal("observation", raw_pack(meta, no_wrist))
        == "TimedObservation safetensors['wrist']: missing camera frame"
    )
    assert refusal("observation", raw_pack({**meta, "exec": "x"}, tensors)).startswith("TimedObservation.exec")
    assert refusal("observation", ENCODED["actions"]).startswith(
        "Observation.data JSON.type: expected 'TimedObservation'"
    )

    meta, tensors = unpack(ENCODED["actions"], "x", LIMIT)
    poisoned = {**tensors, "action_2": torch.tensor([0.0, float("nan"), 0.0, 0.0])}
    assert refusal("actions", raw_pack(meta, poisoned)) == "TimedActions safetensors['action_2']: holds NaN or infinity"
    narrow = {**tensors, "action_0": torch.zeros(3)}
    assert "3 values; expected 4" in refusal("actions", raw_pack(meta, narrow))
    ints = {**tensors, "action_1": torch.zeros(4, dtype=torch.int64)}
    assert refusal("actions", raw_pack(meta, ints)).startswith(
        "TimedActions safetensors['action_1']: dtype torch.int64"
    )

    meta, _ = unpack(ENCODED["setup"], "x", LIMIT)
    bad_device = {**meta, "device": "cuda; rm -rf /"}
    assert refusal("setup", raw_pack(bad_device)).startswith("RemotePolicyConfig.device")
    odd = {**meta, "lerobot_features": {**meta["lerobot_features"], "observation.environment_state": {}}}
    assert refusal("setup", raw_pack(odd)).startswith(
        "RemotePolicyConfig.lerobot_features['observation.environment_state']: not read"
    )


def test_pickles_oversize_and_deep_json_are_refused_before_parsing():
    import pickle

    assert "this is a pickle" in refusal("setup", pickle.dumps(a_setup()))
    assert "this is a pickle" in refusal("observation", pickle.dumps(an_observation()))
    assert "this is a pickle" in refusal("actions", pickle.dumps(a_chunk()))
    data = ENCODED["observation"]
    with pytest.raises(WireError, match=r"over the limit of \d+ \(--max-message-mb"):
        decode_observation(data, SCHEMA, max_bytes=len(data) - 1)
    deep = ("[" * 100_000 + "]" * 100_000).encode()
    assert "not valid JSON" in refusal("setup", len(deep).to_bytes(4, "big") + deep)


def test_the_encoder_refuses_what_json_cannot_carry():
    obs = an_observation()
    obs.observation["elbow.pos"] = float("nan")
    with pytest.raises(ValueError):
        encode_observation(obs)
    obs.observation["elbow.pos"] = object()
    with pytest.raises(TypeError, match=r"observation\['elbow.pos'\]"):
        encode_observation(obs)


def test_setup_checked_against_the_policy():
    policy = SimpleNamespace(
        robot_state_feature=PolicyFeature(FeatureType.STATE, (3,)),
        image_features={
            "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
            "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (1, 64, 64)),
            "observation.images.empty_camera_0": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        },
    )
    check_setup_against_policy(decode_policy_setup(ENCODED["setup"]), policy)  # sizes may differ: LeRobot resizes

    def refused(**features) -> str:
        spec = a_setup()
        spec.lerobot_features = {k: v for k, v in {**spec.lerobot_features, **features}.items() if v is not None}
        with pytest.raises(WireError) as err:
            check_setup_against_policy(decode_policy_setup(encode_policy_setup(spec)), policy)
        return str(err.value)

    wide = {"dtype": "float32", "shape": (4,), "names": [*JOINTS, "wrist.pos"]}
    assert "4 joints; the 'retovla' policy reads (3,)" in refused(**{"observation.state": wide})
    side = {"dtype": "image", "shape": (8, 8, 3), "names": None}
    assert "the policy has no such camera" in refused(**{"observation.images.side": side})
    assert "missing: the policy reads this camera" in refused(**{"observation.images.wrist": None})
    rgb_wrist = {"dtype": "image", "shape": (4, 4, 3), "names": None}
    assert "3 channels; the policy reads 1" in refused(**{"observation.images.wrist": rgb_wrist})


# ---- fuzzing --------------------------------------------------------------------------------------


@FUZZ
@given(kind=KINDS, data=st.binary(max_size=600))
def test_random_bytes_are_refused(kind, data):
    assert decode_or_refuse(kind, data) is None
    framed = len(data).to_bytes(4, "big") + data  # past the length check
    assert decode_or_refuse(kind, framed) is None


@FUZZ
@given(kind=KINDS, cut=st.floats(0, 1, exclude_max=True))
def test_truncated_messages_are_refused(kind, cut):
    data = ENCODED[kind]
    assert decode_or_refuse(kind, data[: int(cut * len(data))]) is None


@FUZZ
@given(kind=KINDS, length=st.integers(0, 2**32 - 1))
def test_wrong_json_lengths_are_refused(kind, length):
    data = ENCODED[kind]
    if length != int.from_bytes(data[:4], "big"):
        assert decode_or_refuse(kind, length.to_bytes(4, "big") + data[4:]) is None


@FUZZ
@given(kind=KINDS, flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1))
def test_flipped_bytes_are_refused_or_still_conform(kind, flips):
    data = bytearray(ENCODED[kind])
    for where, mask in flips:
        data[int(where * len(data))] ^= mask
    decode_or_refuse(kind, bytes(data))


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**30), 10**30)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.sampled_from(list(JOINTS) + list(CAMERAS) + ["task", "action_0", "TimedActions", "image", "float32"]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=4),
    max_leaves=12,
)


def json_paths(value, path=()):
    """Every place in a JSON tree: the root's children, theirs, and so on."""
    children = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in children:
        yield (*path, key)
        yield from json_paths(child, (*path, key))


@FUZZ
@given(kind=KINDS, data=st.data())
def test_any_json_field_replaced_removed_or_added_is_refused_or_still_conforms(kind, data):
    meta, tensors = unpack(ENCODED[kind], "x", LIMIT)
    paths = list(json_paths(meta))
    path = data.draw(st.sampled_from(paths))
    parent = meta
    for key in path[:-1]:
        parent = parent[key]
    action = data.draw(st.sampled_from(["replace", "remove", "add"]))
    if action == "replace":
        parent[path[-1]] = data.draw(JSON_VALUES)
    elif action == "remove":
        del parent[path[-1]]
    elif isinstance(parent, dict):
        parent[data.draw(st.text(max_size=12))] = data.draw(JSON_VALUES)
    else:
        parent.append(data.draw(JSON_VALUES))
    decode_or_refuse(kind, raw_pack(meta, tensors))


DTYPES = [torch.uint8, torch.int8, torch.int64, torch.bool, torch.float16, torch.bfloat16, torch.float32, torch.float64]
TENSORS = st.builds(
    lambda dtype, shape, fill: torch.full(shape, fill, dtype=torch.float64).to(dtype),
    st.sampled_from(DTYPES),
    st.lists(st.integers(0, 9), max_size=3).map(tuple),
    st.sampled_from([0.0, 1.0, 255.0, float("nan"), float("inf")]),
)


@FUZZ
@given(kind=st.sampled_from(["observation", "actions", "setup"]), data=st.data())
def test_any_tensor_replaced_removed_or_added_is_refused_or_still_conforms(kind, data):
    meta, tensors = unpack(ENCODED[kind], "x", LIMIT)
    name = data.draw(st.sampled_from([*sorted(tensors), "front", "action_0", "action_9", "__metadata__x", "task"]))
    removed = data.draw(st.booleans()) and name in tensors
    if removed:
        del tensors[name]
    else:
        tensors[name] = data.draw(TENSORS)
    value = decode_or_refuse(kind, raw_pack(meta, tensors))
    if removed:
        assert value is None
    elif value is not None and kind == "observation":
        assert tensors[name].dtype == torch.uint8 and tuple(tensors[name].shape) == CAMERAS[name]
