"""Weights: round trip, SmolVLA checkpoints into RetoVLA (strictly), the VLM's own loading path, moved checkpoints."""

import logging
import shutil

import pytest
import torch
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from lerobot.processor import PolicyProcessorPipeline
from safetensors.torch import load_file, save_file

from conftest import flow_inputs, make_batch, policy_fields
from lerobot_policy_retovla import RetoVLAConfig, make_retovla_pre_post_processors
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from lerobot_policy_retovla.tiny_vlm import build_tiny_vlm
from lerobot_policy_retovla.vlm_home import tiny_vlm_path


def chunk(policy, seed=0):
    policy.eval()
    return policy.predict_action_chunk(make_batch(with_action=False, seed=seed), noise=flow_inputs()[0])


@pytest.fixture
def smolvla_dir(tiny_vlm, tmp_path):
    torch.manual_seed(0)
    smol = SmolVLAPolicy(SmolVLAConfig(**policy_fields(tiny_vlm)))
    smol.save_pretrained(tmp_path / "smolvla")
    return tmp_path / "smolvla", smol


@pytest.mark.parametrize("layers", ["all", [1]])
def test_save_load_round_trip(tiny_vlm, tmp_path, layers):
    torch.manual_seed(0)
    policy = RetoVLAPolicy(RetoVLAConfig(**policy_fields(tiny_vlm), num_register_tokens=4, register_layers=layers))
    with torch.no_grad():
        policy.model.register_injection.gate.logit.fill_(1.3)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = RetoVLAPolicy.from_pretrained(tmp_path / "ckpt")
    assert isinstance(loaded.config, RetoVLAConfig)
    assert (loaded.config.num_register_tokens, loaded.config.register_layers) == (4, layers)
    assert loaded.new_parameter_names == []
    ref, got = policy.state_dict(), loaded.state_dict()
    assert ref.keys() == got.keys() and all(torch.equal(ref[k], got[k]) for k in ref)
    assert torch.equal(chunk(policy), chunk(loaded))


def test_smolvla_checkpoint_loads_into_retovla(smolvla_dir, caplog):
    path, smol = smolvla_dir
    with caplog.at_level(logging.WARNING):
        reto = RetoVLAPolicy.from_pretrained(path)
    assert isinstance(reto.config, RetoVLAConfig) and reto.config.num_register_tokens == 2
    new = reto.register_parameter_names()
    assert reto.new_parameter_names == sorted(new) and len(new) > 0
    assert "model.spatial_aggregator.registers" in new and "model.register_injection.gate.logit" in new
    assert f"{len(new)} new register parameters" in caplog.text
    for name in new:
        assert name in caplog.text
    ref, got = smol.state_dict(), reto.state_dict()
    assert set(got) - set(ref) == set(new)
    for key, value in ref.items():  # every SmolVLA weight is used
        assert torch.equal(got[key], value), key


def test_smolvla_checkpoint_with_explicit_register_config(smolvla_dir, tiny_vlm):
    path, _ = smolvla_dir
    cfg = RetoVLAConfig(**policy_fields(tiny_vlm), num_register_tokens=16, register_layers="all")
    reto = RetoVLAPolicy.from_pretrained(path, config=cfg)
    assert reto.model.spatial_aggregator.registers.shape[0] == 16
    assert reto.model.register_injection.layers == [1, 3]


def test_extra_or_missing_weights_are_errors(smolvla_dir, tmp_path):
    path, _ = smolvla_dir
    weights = load_file(path / "model.safetensors")
    extra = dict(weights, **{"model.something_else.weight": torch.zeros(2)})
    save_file(extra, path / "model.safetensors")
    with pytest.raises(ValueError, match=r"unexpected keys \['model.something_else.weight'\]"):
        RetoVLAPolicy.from_pretrained(path)
    missing = dict(weights)
    dropped = "model.action_out_proj.weight"
    del missing[dropped]
    save_file(missing, path / "model.safetensors")
    with pytest.raises(ValueError, match=rf"missing keys \['{dropped}'\]"):
        RetoVLAPolicy.from_pretrained(path)


def test_truncated_weights_file_is_a_clear_error(smolvla_dir):
    path, _ = smolvla_dir
    data = (path / "model.safetensors").read_bytes()
    (path / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"Could not load policy weights from .*model\.safetensors"):
        RetoVLAPolicy.from_pretrained(path)


def test_other_policy_type_is_refused(tmp_path):
    ACTConfig(device="cpu", push_to_hub=False)._save_pretrained(tmp_path)
    with pytest.raises(ValueError, match=r"Cannot load a ACTConfig \(type 'act'\) checkpoint as RetoVLA"):
        RetoVLAPolicy.from_pretrained(tmp_path)


def test_vlm_weights_load_through_smolvla_path(tiny_vlm):
    """load_vlm_weights=True reads the VLM folder with transformers, as for SmolVLM2-500M on the hub."""
    policy = RetoVLAPolicy(RetoVLAConfig(**policy_fields(tiny_vlm), load_vlm_weights=True))
    saved = load_file(tiny_vlm / "model.safetensors")
    vlm_state = policy.model.vlm_with_expert.vlm.state_dict()
    checked = 0
    for key, value in saved.items():
        if key in vlm_state:  # the loaded VLM is bf16, as SmolVLA loads it
            assert torch.equal(vlm_state[key], value.to(vlm_state[key].dtype)), key
            checked += 1
    assert checked == len(saved)


def test_tiny_vlm_is_deterministic(tmp_path):
    a, b = build_tiny_vlm(tmp_path / "a"), build_tiny_vlm(tmp_path / "b")
    for name in ("tokenizer.json", "config.json", "processor_config.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    wa, wb = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_moved_checkpoint_loads_on_another_machine(tmp_path, monkeypatch):
    """A checkpoint records its tiny VLM's path; moved to a machine without it, it still loads and acts alike."""
    monkeypatch.setenv("RETOVLA_HOME", str(tmp_path / "home_a"))
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

    vlm_a = ensure_tiny_vlm()
    torch.manual_seed(0)
    cfg = RetoVLAConfig(**policy_fields(vlm_a))
    policy = RetoVLAPolicy(cfg)
    stats = {
        "observation.state": {"mean": torch.zeros(4), "std": torch.ones(4)},
        "action": {"mean": torch.zeros(4), "std": torch.ones(4)},
    }
    pre, _ = make_retovla_pre_post_processors(cfg, stats)
    ckpt = tmp_path / "run" / "ckpt"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt, config_filename="policy_preprocessor.json")
    raw = {"observation.images.cam0": torch.rand(3, 64, 64), "observation.state": torch.randn(4), "task": "push"}
    before = pre(dict(raw))

    moved = tmp_path / "elsewhere" / "ckpt"
    shutil.move(ckpt, moved)
    shutil.rmtree(tmp_path / "home_a")
    monkeypatch.setenv("RETOVLA_HOME", str(tmp_path / "home_b"))
    loaded = RetoVLAPolicy.from_pretrained(moved)
    pre_b = PolicyProcessorPipeline.from_pretrained(moved, config_filename="policy_preprocessor.json")
    assert loaded.config.vlm_model_name == str(tiny_vlm_path())
    assert (tmp_path / "home_b" / "tiny-vlm" / "tiny" / "tokenizer.json").is_file()
    after = pre_b(dict(raw))
    assert torch.equal(before["observation.language.tokens"], after["observation.language.tokens"])
    assert torch.equal(chunk(policy), chunk(loaded))
