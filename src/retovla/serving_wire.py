"""The wire format of `retovla serve` and `retovla robot-client`: JSON + safetensors, never pickle.

LeRobot 0.6.1's async-inference protocol pickles its three payloads, so whoever reaches the port runs
code as the server, and a server runs code on the robot (LeRobot issue #3047). This module replaces only
the payloads' bytes, in the layout of LeRobot's PR #3048 so that a LeRobot release adopting it talks to us:

    [4 bytes: n, big-endian unsigned][n bytes: UTF-8 JSON metadata][safetensors bytes, or nothing]

- PolicySetup.data (robot -> server): JSON "type" "RemotePolicyConfig" with policy_type,
  pretrained_name_or_path, lerobot_features, actions_per_chunk, device, rename_map; no tensors.
- Observation.data (robot -> server, in LeRobot's chunked stream): "TimedObservation" with timestamp,
  timestep, must_go, scalar_data (the joint values by name, and task), numpy_keys (the cameras sent as
  numpy arrays); one tensor per camera, uint8 (H, W, C), named by the camera.
- Actions.data (server -> robot): "TimedActions" with actions = [{timestamp, timestep}, ...]; tensors
  action_0 .. action_{n-1}, each (action_dim,) float.

`lerobot_features` are LeRobot's dataset features as `map_robot_keys_to_lerobot_features` makes them
(`observation.state` with the joint `names`, `observation.images.<camera>` with (H, W, C)).

The decoders check everything before anything is used and raise only `WireError`, whose message names
the field: the size against a stated maximum, the layout, strict JSON (no NaN/Infinity), the exact set of
keys, every type and range, tensor dtypes and shapes against the features the client declared (which the
server checks against the loaded policy, `check_setup_against_policy`), finite values. They build only
dicts, lists, numbers, strings, numpy arrays and tensors. `LegacyPickleCodec` is LeRobot's pickled
protocol, for `--insecure-pickle` on loopback only.
"""

from __future__ import annotations

import json
import math
import pickle  # only LegacyPickleCodec (--insecure-pickle, loopback only) touches it
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

DEFAULT_MAX_MESSAGE_BYTES = 32 * 1024 * 1024
MAX_JSON_BYTES = 1024 * 1024
MAX_STRING = 4096
MAX_JOINTS = 1024
MAX_CAMERAS = 16
MAX_IMAGE_SIDE = 8192
MAX_ACTIONS = 10_000
MAX_ACTION_DIM = 4096
MAX_TIMESTEP = 2**53
STATE_KEY = "observation.state"
CAMERA_PREFIX = "observation.images."
FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
DEVICE = re.compile(r"(cpu|mps|cuda|xpu)(:\d{1,2})?")
POLICY_TYPE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
PICKLE_HINT = (
    "this is a pickle (LeRobot's own pickled protocol), which this server refuses: connect with "
    "`retovla robot-client` (JSON + safetensors), or start both sides with --insecure-pickle on loopback only"
)


class WireError(ValueError):
    """A payload the decoder refused; the message starts with the field at fault."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field


# ---- layout ------------------------------------------------------------------------------------------


def pack(metadata: dict, tensors: dict[str, torch.Tensor] | None = None) -> bytes:
    """[4-byte JSON length][JSON][safetensors]; strict JSON (a NaN or an object JSON lacks is a ValueError)."""
    text = json.dumps(metadata, allow_nan=False, separators=(",", ":")).encode()
    return len(text).to_bytes(4, "big") + text + (save_tensors(tensors) if tensors else b"")


def unpack(data: bytes, what: str, max_bytes: int) -> tuple[dict, dict[str, torch.Tensor]]:
    """Split and parse a payload, checking its size and layout; `what` names it in errors."""
    if not isinstance(data, bytes | bytearray):
        raise WireError(what, f"expected bytes; got {type(data).__name__}")
    if len(data) > max_bytes:
        raise WireError(what, f"{len(data)} bytes, over the limit of {max_bytes} (--max-message-mb on both sides)")
    if data[:1] == b"\x80":  # pickle protocol 2+ opcode PROTO; also a JSON length over 2 GiB
        raise WireError(what, PICKLE_HINT)
    if len(data) < 4:
        raise WireError(what, f"truncated at {len(data)} bytes (the layout starts with a 4-byte JSON length)")
    n = int.from_bytes(data[:4], "big")
    if not 2 <= n <= min(MAX_JSON_BYTES, len(data) - 4):
        raise WireError(
            f"{what}[0:4]", f"JSON length {n} does not fit: {len(data) - 4} bytes follow, at most {MAX_JSON_BYTES}"
        )
    metadata = _parse_json(bytes(data[4 : 4 + n]), what)
    return metadata, _parse_tensors(bytes(data[4 + n :]), what)


def _no_constants(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


def _parse_json(raw: bytes, what: str) -> dict:
    try:
        value = json.loads(raw.decode("utf-8"), parse_constant=_no_constants)
    except (ValueError, RecursionError) as err:  # bad UTF-8, bad JSON, NaN, a 5000-digit integer, deep nesting
        raise WireError(f"{what} JSON", f"not valid JSON ({_short(err)})") from None
    if not isinstance(value, dict):
        raise WireError(f"{what} JSON", f"expected an object; got {type(value).__name__}")
    return value


def _parse_tensors(raw: bytes, what: str) -> dict[str, torch.Tensor]:
    if not raw:
        return {}
    try:
        return load_tensors(raw)
    except Exception as err:  # safetensors' own parser is the judge: whatever it rejects is malformed
        raise WireError(f"{what} safetensors", f"not valid safetensors ({_short(err)})") from None


def _short(value: object, limit: int = 120) -> str:
    text = str(value)
    return text if len(text) <= limit else text[:limit] + "..."


# ---- JSON field checks -------------------------------------------------------------------------------


def _name(key: object) -> str:
    return repr(_short(key, 64))


def _at(where: str, key: str) -> str:
    """`where.key` for a field name, `where['key']` for a feature, joint or camera name."""
    return f"{where}.{key}" if key.isidentifier() else f"{where}[{_name(key)}]"


def _keys(meta: dict, where: str, allowed: set[str], required: set[str]) -> None:
    if not isinstance(meta, dict):
        raise WireError(where, f"expected an object; got {type(meta).__name__}")
    for key in meta:
        if key not in allowed:
            raise WireError(_at(where, key), f"unexpected key (expected {_short(sorted(allowed), 200)})")
    for key in sorted(required - meta.keys()):
        raise WireError(_at(where, key), "missing")


def _type(meta: dict, expected: str, what: str) -> None:
    if meta.get("type") != expected:
        raise WireError(f"{what} JSON.type", f"expected {expected!r}; got {_short(meta.get('type'), 40)!r}")


def _int(value: Any, where: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(where, f"expected an integer; got {type(value).__name__}")
    if not low <= value <= high:
        raise WireError(where, f"{_short(value, 24)} is outside [{low}, {high}]")
    return value


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise WireError(where, f"expected a number; got {type(value).__name__}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise WireError(where, f"{_short(value, 24)} is not finite")
    return number


def _string(value: Any, where: str, limit: int = MAX_STRING) -> str:
    if not isinstance(value, str):
        raise WireError(where, f"expected a string; got {type(value).__name__}")
    if len(value) > limit:
        raise WireError(where, f"{len(value)} characters, over {limit}")
    return value


def _bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise WireError(where, f"expected true or false; got {type(value).__name__}")
    return value


def _list(value: Any, where: str, low: int, high: int) -> list:
    if not isinstance(value, list):
        raise WireError(where, f"expected a list; got {type(value).__name__}")
    if not low <= len(value) <= high:
        raise WireError(where, f"{len(value)} entries; expected {low} to {high}")
    return value


# ---- RemotePolicyConfig ------------------------------------------------------------------------------

SETUP_KEYS = {"type", "policy_type", "pretrained_name_or_path", "lerobot_features", "actions_per_chunk"}
SETUP_OPTIONAL = {"device", "rename_map"}
FEATURE_KEYS = {"dtype", "shape", "names"}


def encode_policy_setup(spec: RemotePolicyConfig) -> bytes:
    """A `RemotePolicyConfig` as the robot client sends it (PolicySetup.data)."""
    features = {key: _feature_json(value) for key, value in spec.lerobot_features.items()}
    return pack(
        {
            "type": "RemotePolicyConfig",
            "policy_type": spec.policy_type,
            "pretrained_name_or_path": str(spec.pretrained_name_or_path),
            "lerobot_features": features,
            "actions_per_chunk": spec.actions_per_chunk,
            "device": spec.device,
            "rename_map": dict(spec.rename_map),
        }
    )


def _feature_json(feature: Any) -> dict:
    if isinstance(feature, dict):  # LeRobot's dataset feature, as a robot client makes it
        return {k: list(v) if isinstance(v, tuple) else v for k, v in feature.items()}
    return {"type": feature.type.value, "shape": list(feature.shape)}  # a PolicyFeature, as PR #3048 writes it


def decode_policy_setup(data: bytes, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> RemotePolicyConfig:
    """PolicySetup.data -> `RemotePolicyConfig`, every field checked (against the policy: see below)."""
    meta, tensors = unpack(data, "PolicySetup.data", max_bytes)
    _type(meta, "RemotePolicyConfig", "PolicySetup.data")
    where = "RemotePolicyConfig"
    _keys(meta, where, SETUP_KEYS | SETUP_OPTIONAL, SETUP_KEYS)
    if tensors:
        raise WireError(f"{where} safetensors", "a policy setup carries no tensors")
    policy_type = _string(meta["policy_type"], f"{where}.policy_type", 64)
    if not POLICY_TYPE.fullmatch(policy_type):
        raise WireError(f"{where}.policy_type", f"{policy_type!r} is not a policy type name")
    device = _string(meta.get("device", "cpu"), f"{where}.device", 16)
    if not DEVICE.fullmatch(device):
        raise WireError(f"{where}.device", f"{device!r} is not a torch device (cpu, cuda, cuda:1, mps, xpu)")
    features = _features(meta["lerobot_features"], f"{where}.lerobot_features", max_bytes)
    return RemotePolicyConfig(
        policy_type=policy_type,
        pretrained_name_or_path=_string(meta["pretrained_name_or_path"], f"{where}.pretrained_name_or_path"),
        lerobot_features=features,
        actions_per_chunk=_int(meta["actions_per_chunk"], f"{where}.actions_per_chunk", 1, MAX_ACTIONS),
        device=device,
        rename_map=_rename_map(meta.get("rename_map", {}), f"{where}.rename_map"),
    )


def _rename_map(value: Any, where: str) -> dict[str, str]:
    if not isinstance(value, dict) or len(value) > 64:
        raise WireError(where, "expected an object of at most 64 string -> string entries")
    return {_string(k, where, 256): _string(v, f"{where}[{_name(k)}]", 256) for k, v in value.items()}


def _features(value: Any, where: str, max_bytes: int) -> dict[str, dict]:
    if not isinstance(value, dict) or not 1 <= len(value) <= MAX_CAMERAS + 1:
        raise WireError(where, f"expected an object of 1 to {MAX_CAMERAS + 1} dataset features")
    features = {}
    for key, feature in value.items():
        field = f"{where}[{_name(key)}]"
        if key == STATE_KEY:
            features[key] = _state_feature(feature, field)
        elif key.startswith(CAMERA_PREFIX) and 0 < len(key) - len(CAMERA_PREFIX) <= 128:
            features[key] = _camera_feature(feature, field)
        else:
            raise WireError(field, "not read by LeRobot's async inference (observation.state, observation.images.*)")
    if STATE_KEY not in features:
        raise WireError(f"{where}[{STATE_KEY!r}]", "missing (LeRobot's async inference reads the joint state)")
    _check_names(features, where)
    frame = sum(math.prod(f["shape"]) for k, f in features.items() if k != STATE_KEY)
    if frame > max_bytes:
        raise WireError(where, f"one observation's cameras take {frame} bytes, over the limit of {max_bytes}")
    return features


def _state_feature(feature: Any, where: str) -> dict:
    _keys(feature, where, FEATURE_KEYS | {"info"}, FEATURE_KEYS)
    if feature["dtype"] != "float32":
        raise WireError(f"{where}.dtype", f"expected 'float32'; got {_short(feature['dtype'], 24)!r}")
    (width,) = _shape(feature["shape"], f"{where}.shape", 1, 1, MAX_JOINTS)
    names = _list(feature["names"], f"{where}.names", width, width)
    for i, name in enumerate(names):
        if not _string(name, f"{where}.names[{i}]", 256) or name == "task":
            raise WireError(f"{where}.names[{i}]", f"{name!r} cannot name a joint")
    if len(set(names)) != width:
        raise WireError(f"{where}.names", "joint names repeat")
    return {"dtype": "float32", "shape": (width,), "names": list(names)}


def _camera_feature(feature: Any, where: str) -> dict:
    _keys(feature, where, FEATURE_KEYS | {"info"}, {"dtype", "shape"})
    if feature["dtype"] not in ("image", "video"):
        raise WireError(f"{where}.dtype", f"expected 'image' or 'video'; got {_short(feature['dtype'], 24)!r}")
    height, width, channels = _shape(feature["shape"], f"{where}.shape", 3, 1, MAX_IMAGE_SIDE)
    if channels not in (1, 3):
        raise WireError(f"{where}.shape", f"(H, W, C) with C = 1 or 3; got C = {channels}")
    names = feature.get("names")
    if names is not None:
        for i, name in enumerate(_list(names, f"{where}.names", 0, 3)):
            _string(name, f"{where}.names[{i}]", 64)
    if not isinstance(feature.get("info", {}), dict):
        raise WireError(f"{where}.info", "expected an object")
    return {"dtype": feature["dtype"], "shape": (height, width, channels), "names": names}


def _shape(value: Any, where: str, ndim: int, low: int, high: int) -> tuple[int, ...]:
    return tuple(_int(d, f"{where}[{i}]", low, high) for i, d in enumerate(_list(value, where, ndim, ndim)))


def _check_names(features: dict[str, dict], where: str) -> None:
    cameras = {k.removeprefix(CAMERA_PREFIX) for k in features if k != STATE_KEY}
    for name in features[STATE_KEY]["names"]:
        if name in cameras:
            raise WireError(f"{where}[{STATE_KEY!r}].names", f"{name!r} is also a camera")
    if "task" in cameras:
        raise WireError(f"{where}['observation.images.task']", "'task' is the instruction, not a camera")


def check_setup_against_policy(spec: RemotePolicyConfig, policy_config: Any) -> None:
    """The client's features against what the loaded policy reads: state width, cameras, channels."""
    where = "RemotePolicyConfig.lerobot_features"
    state = policy_config.robot_state_feature
    width = len(spec.lerobot_features[STATE_KEY]["names"])
    if state is not None and tuple(state.shape) != (width,):
        raise WireError(
            f"{where}[{STATE_KEY!r}]", f"{width} joints; the {spec.policy_type!r} policy reads {tuple(state.shape)}"
        )
    known = policy_config.image_features
    sent = {k: f for k, f in spec.lerobot_features.items() if k.startswith(CAMERA_PREFIX)}
    for key in sorted(sent.keys() - known.keys()):
        raise WireError(f"{where}[{key!r}]", f"the policy has no such camera (its cameras: {sorted(known)})")
    for key in sorted(k for k in known.keys() - sent.keys() if "empty_camera" not in k):
        raise WireError(f"{where}[{key!r}]", "missing: the policy reads this camera")
    for key, feature in sent.items():
        channels = known[key].shape[0]
        if feature["shape"][2] != channels:
            raise WireError(f"{where}[{key!r}].shape", f"{feature['shape'][2]} channels; the policy reads {channels}")


@dataclass(frozen=True)
class ObservationSchema:
    """What a client's observations must hold: its joints (scalar_data) and cameras (tensors), exactly."""

    state_names: tuple[str, ...]
    cameras: dict[str, tuple[int, int, int]]  # raw camera key (without observation.images.) -> (H, W, C)

    @classmethod
    def from_features(cls, features: dict[str, dict]) -> ObservationSchema:
        cameras = {k.removeprefix(CAMERA_PREFIX): tuple(f["shape"]) for k, f in features.items() if k != STATE_KEY}
        return cls(tuple(features[STATE_KEY]["names"]), cameras)


# ---- TimedObservation --------------------------------------------------------------------------------

OBSERVATION_KEYS = {"type", "timestamp", "timestep", "scalar_data"}
OBSERVATION_OPTIONAL = {"must_go", "numpy_keys"}


def encode_observation(obs: TimedObservation) -> bytes:
    """A `TimedObservation` as the robot client sends it (Observation.data): arrays to safetensors."""
    scalars, tensors, numpy_keys = {}, {}, []
    for key, value in obs.get_observation().items():
        if isinstance(value, np.ndarray):
            tensors[key] = torch.from_numpy(np.ascontiguousarray(value))
            numpy_keys.append(key)
        elif isinstance(value, torch.Tensor):
            tensors[key] = value.detach().cpu().contiguous()
        elif isinstance(value, np.generic):
            scalars[key] = value.item()
        elif value is None or isinstance(value, str | int | float):
            scalars[key] = value
        else:
            raise TypeError(f"observation[{key!r}]: cannot send a {type(value).__name__} (numbers, text, arrays)")
    meta = {
        "type": "TimedObservation",
        "timestamp": float(obs.get_timestamp()),
        "timestep": int(obs.get_timestep()),
        "must_go": bool(obs.must_go),
        "scalar_data": scalars,
        "numpy_keys": numpy_keys,
    }
    return pack(meta, tensors)


def decode_observation(
    data: bytes, schema: ObservationSchema, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
) -> TimedObservation:
    """Observation.data -> `TimedObservation` holding exactly the client's declared joints and cameras."""
    meta, tensors = unpack(data, "Observation.data", max_bytes)
    _type(meta, "TimedObservation", "Observation.data")
    where = "TimedObservation"
    _keys(meta, where, OBSERVATION_KEYS | OBSERVATION_OPTIONAL, OBSERVATION_KEYS)
    observation = _scalars(meta["scalar_data"], schema, f"{where}.scalar_data")
    observation |= _images(tensors, meta.get("numpy_keys", []), schema, where)
    return TimedObservation(
        timestamp=_number(meta["timestamp"], f"{where}.timestamp"),
        timestep=_int(meta["timestep"], f"{where}.timestep", -1, MAX_TIMESTEP),
        observation=observation,
        must_go=_bool(meta.get("must_go", False), f"{where}.must_go"),
    )


def _scalars(value: Any, schema: ObservationSchema, where: str) -> dict[str, Any]:
    joints = set(schema.state_names)
    _keys(value, where, joints | {"task"}, joints)
    scalars: dict[str, Any] = {name: _number(value[name], f"{where}[{name!r}]") for name in schema.state_names}
    if "task" in value:
        scalars["task"] = _string(value["task"], f"{where}['task']")
    return scalars


def _images(tensors: dict, numpy_keys: Any, schema: ObservationSchema, where: str) -> dict[str, Any]:
    as_numpy = _list(numpy_keys, f"{where}.numpy_keys", 0, len(schema.cameras))
    for i, key in enumerate(as_numpy):
        if not isinstance(key, str) or key not in schema.cameras or as_numpy.count(key) > 1:
            raise WireError(f"{where}.numpy_keys[{i}]", f"{_short(key, 64)!r} is not a camera, or is there twice")
    for key in tensors:
        if key not in schema.cameras:
            raise WireError(f"{where} safetensors[{_name(key)}]", f"not a camera (cameras: {sorted(schema.cameras)})")
    images = {}
    for key, shape in schema.cameras.items():
        field = f"{where} safetensors[{key!r}]"
        if key not in tensors:
            raise WireError(field, "missing camera frame")
        image = tensors[key]
        if image.dtype != torch.uint8:
            raise WireError(field, f"dtype {image.dtype}; expected torch.uint8 camera frames")
        if tuple(image.shape) != shape:
            raise WireError(field, f"shape {tuple(image.shape)}; declared (H, W, C) = {shape} in the policy setup")
        images[key] = image.numpy() if key in as_numpy else image
    return images


# ---- TimedAction chunks ------------------------------------------------------------------------------


def encode_actions(actions: list[TimedAction]) -> bytes:
    """An action chunk as the server sends it (Actions.data)."""
    meta = {
        "type": "TimedActions",
        "actions": [{"timestamp": float(a.get_timestamp()), "timestep": int(a.get_timestep())} for a in actions],
    }
    return pack(meta, {f"action_{i}": a.get_action().detach().cpu().clone() for i, a in enumerate(actions)})


def decode_actions(
    data: bytes, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, action_dim: int | None = None
) -> list[TimedAction]:
    """Actions.data -> list of `TimedAction`: 1-D float actions of one width (`action_dim` if given), finite."""
    meta, tensors = unpack(data, "Actions.data", max_bytes)
    _type(meta, "TimedActions", "Actions.data")
    _keys(meta, "TimedActions", {"type", "actions"}, {"type", "actions"})
    items = _list(meta["actions"], "TimedActions.actions", 1, MAX_ACTIONS)
    names = {f"action_{i}" for i in range(len(items))}
    for key in tensors:
        if key not in names:
            raise WireError(f"TimedActions safetensors[{_name(key)}]", f"not one of action_0..action_{len(items) - 1}")
    width = action_dim
    chunk = []
    for i, item in enumerate(items):
        where = f"TimedActions.actions[{i}]"
        _keys(item, where, {"timestamp", "timestep"}, {"timestamp", "timestep"})
        action = _action(tensors.get(f"action_{i}"), f"TimedActions safetensors['action_{i}']", width)
        width = action.shape[0]
        timestamp = _number(item["timestamp"], f"{where}.timestamp")
        timestep = _int(item["timestep"], f"{where}.timestep", -1, MAX_TIMESTEP)
        chunk.append(TimedAction(timestamp=timestamp, timestep=timestep, action=action))
    return chunk


def _action(action: torch.Tensor | None, where: str, width: int | None) -> torch.Tensor:
    if action is None:
        raise WireError(where, "missing")
    if action.dtype not in FLOAT_DTYPES:
        raise WireError(where, f"dtype {action.dtype}; expected a float dtype")
    if action.ndim != 1 or not 1 <= action.shape[0] <= MAX_ACTION_DIM:
        raise WireError(where, f"shape {tuple(action.shape)}; expected (action_dim,)")
    if width is not None and action.shape[0] != width:
        raise WireError(where, f"{action.shape[0]} values; expected {width} (the robot's action features)")
    if not bool(torch.isfinite(action).all()):
        raise WireError(where, "holds NaN or infinity")
    return action


# ---- the robot client's side ---------------------------------------------------------------------------


class ClientWire:
    """Stands in for the `pickle` module inside LeRobot's client methods: the safe format both ways."""

    def __init__(self, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, action_dim: int | None = None):
        self.max_bytes, self.action_dim = max_bytes, action_dim

    def dumps(self, obj: Any) -> bytes:
        if isinstance(obj, RemotePolicyConfig):
            return encode_policy_setup(obj)
        if isinstance(obj, TimedObservation):
            return encode_observation(obj)
        raise TypeError(f"the wire format carries policy setups and observations, not {type(obj).__name__}")

    def loads(self, data: bytes) -> list[TimedAction]:
        return decode_actions(data, self.max_bytes, self.action_dim)


# ---- the server's codecs ------------------------------------------------------------------------------


class SafeCodec:
    """The server's side of the wire: decode what clients send, encode the action chunks."""

    insecure = False

    def __init__(self, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES):
        self.max_bytes = max_bytes

    def policy_setup(self, data: bytes) -> RemotePolicyConfig:
        return decode_policy_setup(data, self.max_bytes)

    def schema(self, spec: RemotePolicyConfig, policy_config: Any) -> ObservationSchema:
        check_setup_against_policy(spec, policy_config)
        return ObservationSchema.from_features(spec.lerobot_features)

    def observation(self, data: bytes, schema: ObservationSchema | None) -> TimedObservation:
        return decode_observation(data, schema, self.max_bytes)

    def actions(self, actions: list[TimedAction]) -> bytes:
        return encode_actions(actions)


class LegacyPickleCodec(SafeCodec):
    """LeRobot 0.6.1's pickled payloads (`--insecure-pickle`): unpickling runs whatever the sender chose."""

    insecure = True

    def policy_setup(self, data: bytes) -> RemotePolicyConfig:
        return self._unpickle(data, RemotePolicyConfig, "PolicySetup.data")

    def schema(self, spec: RemotePolicyConfig, policy_config: Any) -> None:
        return None

    def observation(self, data: bytes, schema: ObservationSchema | None) -> TimedObservation:
        return self._unpickle(data, TimedObservation, "Observation.data")

    def actions(self, actions: list[TimedAction]) -> bytes:
        return pickle.dumps(actions)

    @staticmethod
    def _unpickle(data: bytes, expected: type, what: str) -> Any:
        try:
            value = pickle.loads(data)  # nosec: --insecure-pickle, refused unless bound to loopback
        except Exception as err:  # a stream cut short
            raise WireError(what, f"not a complete pickle ({_short(err)})") from None
        if not isinstance(value, expected):
            raise WireError(what, f"expected a {expected.__name__}; got {type(value).__name__}")
        return value
