"""What a deployment declares to robots (LeRobot 0.7's `FeatureSpec`s), read from the checkpoint.

LeRobot's `lerobot-policy-server` wants every observation and the action spelled out on its command line
(`ServerConfig.features`, `.action_feature`, `.semantics`). `retovla serve CHECKPOINT` reads them instead:
`observation.state` and each camera of the checkpoint's input features (HWC uint8 RGB at the checkpoint's
size, or at `--camera NAME=HxW`, the robot's camera size: the policy resizes), `action` of its output
width. Component names (LeRobot's rollout needs the action's, to match the robot's motors) come from
`--state-names`/`--action-names`, else from the training dataset's `meta/info.json` when the checkpoint's
`train_config.json` names a dataset folder that exists here, else none.
"""

from __future__ import annotations

import json
from pathlib import Path

from lerobot.configs import PreTrainedConfig
from lerobot.inference import FeatureSpec
from lerobot.utils.import_utils import register_third_party_plugins

STATE = "observation.state"
CAMERA_PREFIX = "observation.images."


def dataset_names(checkpoint: str | Path) -> dict[str, tuple[str, ...]]:
    """{feature: component names} from the training dataset's info.json, when the checkpoint leads to one."""
    train_config = Path(checkpoint) / "train_config.json"
    try:
        root = json.loads(train_config.read_text())["dataset"]["root"]
        features = json.loads((Path(root) / "meta" / "info.json").read_text())["features"]
    except (OSError, KeyError, TypeError, ValueError):
        return {}
    names = {}
    for key in (STATE, "action"):
        value = features.get(key, {}).get("names")
        if isinstance(value, dict):  # LeRobot's older {"motors": [...]} layout
            value = next(iter(value.values()), None)
        if isinstance(value, list) and all(isinstance(n, str) for n in value):
            names[key] = tuple(value)
    return names


def deployment_features(
    checkpoint: str | Path,
    semantics: str,
    cameras: dict[str, tuple[int, int]] | None = None,
    state_names: tuple[str, ...] | None = None,
    action_names: tuple[str, ...] | None = None,
) -> tuple[list[FeatureSpec], FeatureSpec]:
    """(observation features in the checkpoint's order, the action feature) of a LeRobot checkpoint.

    `cameras`: {camera name (without `observation.images.`): (height, width)} the robot sends instead of
    the checkpoint's size. Placeholder cameras (`empty_camera_*`) are the policy's own and not declared.
    """
    register_third_party_plugins()  # policy types of plugins, `retovla` among them
    config = PreTrainedConfig.from_pretrained(checkpoint)
    found = dataset_names(checkpoint)
    cameras = dict(cameras or {})
    features = []
    for key, feature in config.input_features.items():
        if key == STATE:
            names = found.get(STATE, ()) if state_names is None else tuple(state_names)
            features.append(FeatureSpec(key, tuple(feature.shape), "float32", names=names, semantics=semantics))
        elif key.startswith(CAMERA_PREFIX) and "empty_camera" not in key:
            channels, height, width = feature.shape
            if channels != 3:
                raise ValueError(f"{key}: {channels} channels; LeRobot's remote inference sends RGB cameras only")
            height, width = cameras.pop(key.removeprefix(CAMERA_PREFIX), (height, width))
            features.append(FeatureSpec(key, (height, width, 3), "uint8", kind="rgb", semantics=semantics))
        elif not key.startswith(CAMERA_PREFIX):
            raise ValueError(f"{key}: not an observation this server can declare (state and RGB cameras only)")
    if cameras:
        known = sorted(k.removeprefix(CAMERA_PREFIX) for k in config.image_features if "empty_camera" not in k)
        raise ValueError(f"--camera {', '.join(sorted(cameras))}: the checkpoint has no such camera (it has {known})")
    action = config.output_features["action"]
    names = found.get("action", ()) if action_names is None else tuple(action_names)
    return features, FeatureSpec("action", tuple(action.shape), "float32", names=names, semantics=semantics)


def parse_camera(text: str) -> tuple[str, tuple[int, int]]:
    """`front=480x640` -> ("front", (480, 640))."""
    name, _, size = text.partition("=")
    try:
        height, width = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise ValueError(f"--camera {text!r}: expected NAME=HEIGHTxWIDTH, e.g. front=480x640") from None
    if not name or height <= 0 or width <= 0:
        raise ValueError(f"--camera {text!r}: expected NAME=HEIGHTxWIDTH, e.g. front=480x640")
    return name, (height, width)
