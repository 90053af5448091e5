"""Malformed inputs to the policy fail at the door with errors that name the key (issue 8, part 1)."""

import logging
import os

import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from conftest import ACTION_DIM, CHUNK, STATE_DIM, camera_key, make_batch, policy_fields
from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from lerobot_policy_retovla.validation import BatchError

STATE, TOKENS, MASK = "observation.state", "observation.language.tokens", "observation.language.attention_mask"


@pytest.fixture(scope="module")
def policy(tiny_vlm):
    torch.manual_seed(0)
    p = RetoVLAPolicy(RetoVLAConfig(**policy_fields(tiny_vlm, cameras=2)))
    p.eval()
    return p


def act(policy, batch):
    policy.reset()
    return policy.select_action(batch)


def train(policy, batch):
    policy.train()
    try:
        return policy.forward(batch)[0]
    finally:
        policy.eval()


def edited(cameras=2, with_action=False, **changes):
    batch = make_batch(cameras=cameras, with_action=with_action)
    for key, value in changes.items():
        key = {"state": STATE, "tokens": TOKENS, "mask": MASK, "cam0": camera_key(0), "cam1": camera_key(1)}.get(
            key, key
        )
        if value is None:
            del batch[key]
        else:
            batch[key] = value(batch[key]) if callable(value) else value
    return batch


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"cam1": None}, r"missing camera\(s\) \['observation.images.cam1'\]"),
        ({"cam0": lambda x: x[:, :1]}, "observation.images.cam0: expected 3 channels"),
        ({"cam0": lambda x: x.permute(0, 2, 3, 1)}, "channels last"),
        ({"cam0": lambda x: (x * 255).long()}, "use image.float"),
        ({"cam0": lambda x: x * 255}, r"expected values in \[0, 1\]"),
        ({"cam0": lambda x: x[0]}, "observation.images.cam0: expected B x 3 x H x W"),
        (
            {"cam1": lambda x: x.index_fill(0, torch.tensor([1]), float("nan"))},
            r"cam1: contains NaN \(batch rows \[1\]",
        ),
        ({"state": lambda x: x.index_fill(1, torch.tensor([0]), float("inf"))}, "observation.state: contains inf"),
        ({"state": lambda x: torch.zeros(2, 40)}, "40 dims exceed max_state_dim = 32"),
        ({"state": lambda x: torch.zeros(2, STATE_DIM + 1)}, f"expected {STATE_DIM} dims"),
        ({"state": None}, "missing observation.state"),
        ({"state": lambda x: x.long()}, "observation.state: expected float"),
        ({"tokens": None}, "missing observation.language.tokens"),
        ({"mask": lambda m: torch.zeros_like(m)}, r"rows \[0, 1\] have no instruction token"),
        ({"tokens": lambda t: t.repeat(1, 10), "mask": lambda m: m.repeat(1, 10)}, "exceed tokenizer_max_length"),
        ({"mask": lambda m: m[:, :3]}, "expected the tokens' shape"),
        ({"tokens": lambda t: t.float()}, "expected int64 token ids"),
        ({"state": lambda x: x[:1]}, "batch sizes differ between keys"),
        ({"cam1": lambda x: x.repeat(2, 1, 1, 1)}, "batch sizes differ"),
    ],
)
def test_malformed_observations_name_the_problem(policy, changes, message):
    with pytest.raises(BatchError, match=message):
        act(policy, edited(**changes))
    with pytest.raises(BatchError, match=message):
        train(policy, edited(with_action=True, **changes))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"action": None}, "missing action"),
        (
            {"action": lambda a: a.index_fill(0, torch.tensor([0]), float("nan"))},
            r"action: contains NaN \(batch rows \[0\]",
        ),
        ({"action": lambda a: torch.zeros(2, CHUNK, 33)}, "33 dims exceed max_action_dim = 32"),
        ({"action": lambda a: a[:, :, :2]}, f"expected B x {CHUNK} x {ACTION_DIM}"),
        ({"action": lambda a: a[:, :3]}, f"expected B x {CHUNK} x {ACTION_DIM}"),
        ({"action_is_pad": lambda p: p[:, :2]}, "action_is_pad: expected"),
        ({"action": lambda a: a[:1], "action_is_pad": lambda p: p[:1]}, "batch sizes differ"),
    ],
)
def test_malformed_training_batches_name_the_problem(policy, changes, message):
    with pytest.raises(BatchError, match=message):
        train(policy, edited(with_action=True, **changes))


def test_documented_handling(policy, caplog):
    """Another image size is resized with padding; an extra camera is ignored with one warning; a missing
    camera is given with its padding mask False and then leaves no trace in the actions."""
    noise = torch.randn(2, CHUNK, 32, generator=torch.Generator().manual_seed(3))
    base = policy.predict_action_chunk(edited(), noise=noise)
    resized = policy.predict_action_chunk(edited(cam0=lambda x: torch.rand(2, 3, 48, 80)), noise=noise)
    assert resized.shape == base.shape and torch.isfinite(resized).all()
    with caplog.at_level(logging.WARNING):
        extra = policy.predict_action_chunk(
            edited(**{"observation.images.wrist": torch.rand(2, 3, 64, 64)}), noise=noise
        )
    assert torch.equal(extra, base) and "observation.images.wrist" in caplog.text
    masked = [
        policy.predict_action_chunk(
            edited(
                cam1=torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(s)),
                **{f"{camera_key(1)}_padding_mask": torch.zeros(2, dtype=torch.bool)},
            ),
            noise=noise,
        )
        for s in (0, 1)
    ]
    assert torch.allclose(masked[0], masked[1], atol=1e-6) and not torch.allclose(masked[0], base, atol=1e-4)


def test_preprocessor_truncates_an_over_long_instruction(tiny_vlm):
    from lerobot_policy_retovla import make_retovla_pre_post_processors

    config = RetoVLAConfig(**policy_fields(tiny_vlm, cameras=1))
    stats = {k: {"mean": torch.zeros(d), "std": torch.ones(d)} for k, d in ((STATE, STATE_DIM), ("action", ACTION_DIM))}
    pre, _ = make_retovla_pre_post_processors(config, stats)
    obs = {camera_key(0): torch.rand(3, 64, 64), STATE: torch.zeros(STATE_DIM), "task": "pick up the block " * 60}
    batch = pre(obs)
    assert batch[TOKENS].shape == (1, config.tokenizer_max_length)
    torch.manual_seed(0)
    policy = RetoVLAPolicy(config)
    assert policy.select_action(batch).shape == (1, ACTION_DIM)


# ------------------------------------------------------------------------------ property-based
def _mutation():
    bad_values = st.sampled_from([float("nan"), float("inf"), -float("inf"), 300.0, -5.0])
    return st.one_of(
        st.tuples(st.just("drop"), st.sampled_from([camera_key(0), camera_key(1), STATE, TOKENS, MASK, "action"])),
        st.tuples(st.just("poison"), st.sampled_from([camera_key(0), STATE, "action"]), bad_values),
        st.tuples(st.just("batch"), st.sampled_from([camera_key(1), STATE, TOKENS, "action"]), st.integers(1, 4)),
        st.tuples(st.just("width"), st.sampled_from([STATE, "action"]), st.integers(0, 40)),
        st.tuples(
            st.just("image"),
            st.sampled_from([camera_key(0), camera_key(1)]),
            st.integers(1, 4),
            st.integers(8, 96),
            st.integers(8, 96),
        ),
        st.tuples(
            st.just("dtype"),
            st.sampled_from([camera_key(0), STATE, TOKENS, MASK, "action"]),
            st.sampled_from([torch.uint8, torch.int64, torch.float16, torch.bool, torch.float64]),
        ),
        st.tuples(st.just("tokens"), st.integers(0, 60)),
        st.tuples(st.just("extra"), st.sampled_from(["observation.images.extra", "observation.environment_state"])),
        st.tuples(st.just("rank"), st.sampled_from([camera_key(0), STATE, TOKENS, "action"])),
    )


def _apply(batch: dict, mutation) -> None:
    kind, key, *args = mutation if len(mutation) > 1 else (*mutation, None)
    if kind == "drop":
        batch.pop(key, None)
    elif kind == "poison" and key in batch and batch[key].is_floating_point() and batch[key].numel():
        # NaN/inf exist only in floats, and only where there is an element (a width of 0 leaves none)
        batch[key] = batch[key].clone().flatten().index_fill(0, torch.tensor([0]), args[0]).view_as(batch[key])
    elif kind == "batch" and key in batch:
        batch[key] = batch[key][:1].expand(args[0], *batch[key].shape[1:]).clone()
    elif kind == "width" and key in batch:
        batch[key] = torch.randn(*batch[key].shape[:-1], args[0])
    elif kind == "image":
        batch[key] = torch.rand(2, args[0], args[1], args[2])
    elif kind == "dtype" and key in batch:
        batch[key] = batch[key].to(args[0])
    elif kind == "tokens":
        batch[TOKENS] = torch.randint(0, 300, (2, key))
        batch[MASK] = torch.ones(2, key, dtype=torch.bool)
    elif kind == "extra":
        batch[key] = torch.rand(2, 3, 64, 64)
    elif kind == "rank" and key in batch:
        batch[key] = batch[key][None]


@settings(
    max_examples=int(os.environ.get("HYPOTHESIS_EXAMPLES", "60")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(mutations=st.lists(_mutation(), min_size=1, max_size=3), training=st.booleans())
@example(mutations=[("width", STATE, 0), ("poison", STATE, float("nan"))], training=False)  # an empty state, poisoned
def test_random_malformed_batches_fail_only_with_our_error(policy, mutations, training):
    """Any mix of malformations either works or raises BatchError: never an error from inside the model."""
    batch = make_batch(cameras=2, with_action=training)
    for m in mutations:
        _apply(batch, m)
    try:
        out = train(policy, batch) if training else act(policy, batch)
    except BatchError:
        return
    assert torch.isfinite(out).all()


# ------------------------------------------------------------------------------ raw observations (issue 13)
@pytest.fixture(scope="module")
def processors(tiny_vlm, tmp_path_factory):
    """The policy's saved preprocessor / postprocessor, loaded back from disk as lerobot-eval loads them."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_retovla import make_retovla_pre_post_processors

    config = RetoVLAConfig(**policy_fields(tiny_vlm, cameras=2))
    stats = {k: {"mean": torch.zeros(d), "std": torch.ones(d)} for k, d in ((STATE, STATE_DIM), ("action", ACTION_DIM))}
    folder = tmp_path_factory.mktemp("processors")
    for pipeline in make_retovla_pre_post_processors(config, stats):
        pipeline.save_pretrained(folder)
    return make_pre_post_processors(config, pretrained_path=str(folder))


def raw(batch_size: int | None = None, **changes) -> dict:
    """A raw observation as a robot sends it (unbatched unless `batch_size`), with `changes` applied."""
    shape = () if batch_size is None else (batch_size,)
    obs = {camera_key(i): torch.rand(*shape, 3, 64, 64) for i in range(2)}
    obs[STATE] = torch.zeros(*shape, STATE_DIM)
    obs["task"] = "pick up the red block" if batch_size is None else ["pick up the red block"] * batch_size
    for key, value in changes.items():
        key = {"state": STATE, "cam0": camera_key(0), "cam1": camera_key(1)}.get(key, key)
        if value is None:
            del obs[key]
        else:
            obs[key] = value(obs[key]) if callable(value) else value
    return obs


RAW_MALFORMATIONS = [
    ({"cam1": None}, r"missing camera\(s\) \['observation.images.cam1'\]"),
    ({"cam0": lambda x: x[:1]}, "observation.images.cam0: expected 3 channels"),
    ({"cam0": lambda x: x.permute(1, 2, 0)}, "channels last"),
    ({"cam0": lambda x: (x * 255).long()}, "use image.float"),
    ({"cam0": lambda x: x * 255}, r"expected values in \[0, 1\]"),
    ({"cam0": lambda x: x[0]}, "observation.images.cam0: expected B x 3 x H x W"),
    ({"cam0": lambda x: x.numpy()}, "expected a torch tensor; got numpy ndarray"),
    ({"cam1": lambda x: x.index_fill(0, torch.tensor([1]), float("nan"))}, "cam1: contains NaN"),
    ({"state": lambda x: x.index_fill(0, torch.tensor([0]), float("inf"))}, "observation.state: contains inf"),
    ({"state": lambda x: torch.zeros(40)}, "40 dims exceed max_state_dim = 32"),
    ({"state": lambda x: torch.zeros(7)}, f"expected {STATE_DIM} dims"),  # the reproduction of issue 13
    ({"state": None}, "missing observation.state"),
    ({"state": lambda x: x.long()}, "observation.state: expected float"),
    ({"state": lambda x: torch.zeros(2, STATE_DIM)}, "batch sizes differ between keys"),
    ({"task": None}, "missing task"),
    ({"task": "  "}, r"task: rows \[0\] are empty"),
    ({"task": 3}, "task: expected a string or a list of strings"),
    ({"task": ["a", "b"]}, "task: 2 instructions for a batch of 1"),
]


@pytest.mark.parametrize(("changes", "message"), RAW_MALFORMATIONS)
def test_raw_observations_are_checked_before_lerobots_steps(processors, policy, changes, message):
    """Through the checkpoint's own preprocessor, as a robot loop or lerobot-eval calls it: our error, not the
    normalizer's (a 7-wide state for a 4-wide policy raised a broadcasting RuntimeError there)."""
    pre, _ = processors
    with pytest.raises(BatchError, match=message):
        policy.select_action(pre(raw(**changes)))


def test_well_formed_raw_observations_pass_unbatched_and_batched(processors, policy):
    pre, post = processors
    for batch_size in (None, 3):
        policy.reset()
        action = post(policy.select_action(pre(raw(batch_size))))
        assert action.shape == (batch_size or 1, ACTION_DIM) and torch.isfinite(action).all()


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (torch.zeros(1, ACTION_DIM + 3), f"expected B x {ACTION_DIM}"),
        (torch.full((1, ACTION_DIM), float("nan")), "action: contains NaN"),
        (torch.zeros(1, ACTION_DIM, dtype=torch.long), "action: expected float"),
    ],
)
def test_postprocessor_refuses_actions_it_cannot_unnormalise(processors, action, message):
    _, post = processors
    with pytest.raises(BatchError, match=message):
        post(action)
