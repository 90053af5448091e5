"""`retovla export CKPT --out DIR`: a RetoVLA or SmolVLA checkpoint as ONNX graphs + what pre/post-processing needs.

Hooked into `retovla` by `add_export_parser(sub)` in cli.build_parser; see the package docstring (retovla.export) for
the format.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .files import EXPORTERS, OPSET

DESCRIPTION = """\
Writes the policy of a checkpoint folder (RetoVLA, or LeRobot SmolVLA: K = 0) as two ONNX graphs, prefix.onnx
(vision encoder + VLM + Spatial Context Aggregator + register K/V: once per observation) and flow_step.onnx
(one flow-matching step of the action expert), plus policy.json (inputs, shapes, settings),
normalization.safetensors (the preprocessor's and postprocessor's statistics) and tokenizer.json (the task
prompt's tokenizer, as LeRobot's preprocessor runs it). Weights are exported in float32; batch is dynamic.
Run it with retovla.export.runtime.OnnxPolicy (onnxruntime):

  from retovla.export.runtime import OnnxPolicy
  policy = OnnxPolicy("DIR")
  actions = policy.predict_action_chunk({"observation.images.cam0": image, "observation.state": state},
                                        task="pick up the cube")   # B x chunk x action_dim, robot units

With --verify (default) the export is checked against the PyTorch policy on random inputs and the largest
action difference is printed and recorded in policy.json.
"""


def load_for_export(checkpoint: str | Path):
    """(policy in float32 on CPU, preprocessor, postprocessor) of a LeRobot checkpoint folder (retovla or smolvla).

    A smolvla checkpoint is loaded as LeRobot's own SmolVLAPolicy, so its export is SmolVLA's network (K = 0)."""
    # heavy (LeRobot; scipy through evaluation's statistics): loaded with the checkpoint, not for the parser
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    from ..checkpoint_evaluation import check_checkpoint_folder

    register_third_party_plugins()  # the retovla policy type and its processor steps
    checkpoint = Path(checkpoint)
    check_checkpoint_folder(checkpoint)
    config = PreTrainedConfig.from_pretrained(checkpoint)
    if config.type not in ("retovla", "smolvla"):
        raise ValueError(f"{checkpoint}: a {config.type!r} checkpoint; export takes retovla and smolvla ones")
    config.device = "cpu"
    config.pretrained_path = checkpoint
    policy = get_policy_class(config.type).from_pretrained(checkpoint, config=config)
    if not (checkpoint / "policy_preprocessor.json").is_file():
        raise FileNotFoundError(
            f"{checkpoint} has no policy_preprocessor.json (normalisation statistics, tokenizer); "
            "export a checkpoint saved by lerobot-train, which writes it."
        )
    pre, post = make_pre_post_processors(
        config, pretrained_path=str(checkpoint), preprocessor_overrides={"device_processor": {"device": "cpu"}}
    )
    return policy.float().eval(), pre, post


def _export(args: argparse.Namespace) -> None:
    from .writer import export_policy  # heavy: torch (the graphs and their export)

    policy, pre, post = load_for_export(args.checkpoint)
    meta = export_policy(
        policy, args.out, pre, post, opset=args.opset, exporter=args.exporter, verify=args.verify, log=print
    )
    regs = meta["num_register_tokens"]
    what = f"K={regs} registers at layers {meta['register_layers']}" if regs else "no registers (SmolVLA's network)"
    print(
        f"exported {meta['policy_type']} ({what}, {len(meta['cameras'])} camera(s), chunk {meta['chunk_size']}, "
        f"{meta['num_steps']} flow steps) to {args.out} in {meta['export_seconds']} s"
    )
    if meta.get("tokenizer") is None:
        print("note: no tokenizer exported; OnnxPolicy.predict_action_chunk needs tokens= and token_mask=")
    check = meta.get("verification")
    if check:
        print(
            f"onnxruntime vs PyTorch, same inputs and noise: max |delta a| = {check['max_abs_action_difference']:.2e} "
            f"(actions up to {check['max_abs_action']:.2f})"
        )


def add_export_parser(sub: argparse._SubParsersAction) -> None:
    """Adds `export` to the `retovla` subcommands."""
    p = sub.add_parser(
        "export",
        help="write a RetoVLA / SmolVLA checkpoint as ONNX (prefix + flow-step graphs) for onnxruntime",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("checkpoint", help="checkpoint folder (.../pretrained_model), RetoVLA or SmolVLA")
    p.add_argument("--out", required=True, help="output folder (created; files in it are replaced)")
    p.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset (default: {OPSET})")
    p.add_argument(
        "--exporter",
        choices=EXPORTERS,
        default="torchscript",
        help="torch.onnx exporter: torchscript (default, fast) or dynamo (torch.export; about 10x slower to export)",
    )
    p.add_argument(
        "--verify",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="check onnxruntime's actions against PyTorch's on random inputs (default: on)",
    )
    p.set_defaults(func=_export)
