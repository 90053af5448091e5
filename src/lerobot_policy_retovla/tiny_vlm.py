"""A tiny SmolVLM, built offline, for tests and for the embedded default run.

SmolVLA needs a VLM folder (config, weights, processor with tokenizer) that `transformers` can load
with `AutoConfig` / `AutoModelForImageTextToText` / `AutoProcessor`, exactly like
`HuggingFaceTB/SmolVLM2-500M-Video-Instruct`. The hub is not reachable here, so this module writes one
with the same architecture at toy width:

- a SigLIP-style vision encoder and the pixel-shuffle connector of SmolVLM,
- a Llama-style text model (the part SmolVLA cuts and pairs with its action expert),
- a byte-level BPE tokenizer trained locally with `tokenizers` on a fixed corpus, carrying the special
  tokens SmolVLA reads (`fake_image_token`, `global_image_token`, `image_token`).

Everything is deterministic for a given preset, so the folder can be rebuilt on any machine and a
checkpoint trained on it loads there (see `vlm_home.resolve_vlm_name`). The weights are random: a
policy checkpoint carries its own copy of the VLM weights, so only config and tokenizer must match.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

#: Special tokens SmolVLA's `VLAFlowMatching` reads from `processor.tokenizer` (LeRobot 0.6-0.7).
IMAGE_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
PAD_TOKEN = "<|endoftext|>"

# The corpus the tokenizer is trained on: the instruction vocabulary of the benchmarks this project
# runs (Meta-World, LIBERO) plus plain English glue. Changing it changes token ids, so it is frozen;
# a new corpus needs a new preset name.
_CORPUS = """
pick up the object and place it at the goal position. put the block in the bowl.
push the puck to the goal. reach the goal position. press the button from the top.
open the drawer. close the drawer. place the object on the shelf. insert the peg into the hole.
pick and place the object while avoiding the wall. assemble the nut onto the peg. pull the stick.
push the button on the wall. press the handle down. open the door. close the window.
turn the faucet. slide the plate into the cabinet. sweep the cube into the hole. lift the cup.
pick up the black bowl between the plate and the ramekin and place it on the plate.
pick up the alphabet soup and place it in the basket. put the wine bottle on top of the cabinet.
open the top drawer and put the bowl inside. turn on the stove and put the moka pot on it.
put both the cream cheese box and the butter in the basket. left right front back top bottom
red green blue yellow white black small large near far next to on in under above below behind
the a an of to and with from into onto it is this that robot arm gripper camera table scene task
0 1 2 3 4 5 6 7 8 9
"""


@dataclass(frozen=True)
class TinyVLMSpec:
    """Shape of a tiny SmolVLM. Images are `image_size` pixels square; each camera becomes
    `(image_size // patch_size) ** 2 / scale_factor ** 2` tokens in the VLM."""

    image_size: int = 64
    patch_size: int = 8
    scale_factor: int = 2
    vision_hidden: int = 32
    vision_layers: int = 2
    vision_heads: int = 2
    vision_intermediate: int = 64
    text_hidden: int = 64
    text_layers: int = 4
    text_heads: int = 4
    text_kv_heads: int = 2
    text_intermediate: int = 128
    vocab_size: int = 512  # of the trained tokenizer
    model_vocab_size: int | None = None  # embedding rows; None = the tokenizer's size
    seed: int = 0
    with_weights: bool = True  # False: config + tokenizer only (enough for load_vlm_weights=False)

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2 // self.scale_factor**2


#: Named presets. The name is part of the folder's stable location (see `vlm_home`).
PRESETS: dict[str, TinyVLMSpec] = {
    "tiny": TinyVLMSpec(),
    "tiny-96": TinyVLMSpec(image_size=96, patch_size=12),
    # SmolVLM2-500M-Video-Instruct's shape (random weights, toy tokenizer): for parameter counts and
    # speed benchmarks of the full SmolVLA shape. 512 px, patch 16, pixel shuffle 4 -> 64 tokens/image.
    "smolvlm2-500m-shape": TinyVLMSpec(
        image_size=512,
        patch_size=16,
        scale_factor=4,
        vision_hidden=768,
        vision_layers=12,
        vision_heads=12,
        vision_intermediate=3072,
        text_hidden=960,
        text_layers=32,
        text_heads=15,
        text_kv_heads=5,
        text_intermediate=2560,
        model_vocab_size=49280,
        with_weights=False,
    ),
}


def train_tokenizer(vocab_size: int):
    """Byte-level BPE trained on the frozen corpus; returns a `PreTrainedTokenizerFast`."""
    # transformers (and tokenizers' trainers): loaded when a tiny VLM is built, not with the plugin
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    special = [PAD_TOKEN, *IMAGE_TOKENS.values()]
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=special,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    lines = [line.strip() for line in _CORPUS.strip().splitlines()]
    tok.train_from_iterator(lines, trainer=trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token=PAD_TOKEN,
        eos_token=PAD_TOKEN,
        bos_token=PAD_TOKEN,
        unk_token=PAD_TOKEN,
        extra_special_tokens=dict(IMAGE_TOKENS),
        model_max_length=512,
    )


def build_config(spec: TinyVLMSpec, vocab_size: int, image_token_id: int, pad_token_id: int):
    """A `SmolVLMConfig` of the given shape (SigLIP vision, Llama text)."""
    # transformers: loaded when a tiny VLM is built, not with the plugin
    from transformers import LlamaConfig, SmolVLMConfig
    from transformers.models.smolvlm.configuration_smolvlm import SmolVLMVisionConfig

    vision = SmolVLMVisionConfig(
        hidden_size=spec.vision_hidden,
        intermediate_size=spec.vision_intermediate,
        num_hidden_layers=spec.vision_layers,
        num_attention_heads=spec.vision_heads,
        image_size=spec.image_size,
        patch_size=spec.patch_size,
    )
    text = LlamaConfig(
        vocab_size=vocab_size,
        hidden_size=spec.text_hidden,
        intermediate_size=spec.text_intermediate,
        num_hidden_layers=spec.text_layers,
        num_attention_heads=spec.text_heads,
        num_key_value_heads=spec.text_kv_heads,
        head_dim=spec.text_hidden // spec.text_heads,
        max_position_embeddings=2048,
        pad_token_id=pad_token_id,
    )
    return SmolVLMConfig(
        vision_config=vision.to_dict(),
        text_config=text.to_dict(),
        scale_factor=spec.scale_factor,
        image_token_id=image_token_id,
        tie_word_embeddings=False,
    )


def build_tiny_vlm(out_dir: str | Path, spec: TinyVLMSpec | str = "tiny", weights: bool = True) -> Path:
    """Write a loadable tiny SmolVLM folder to `out_dir` and return its path.

    The folder holds `config.json`, `model.safetensors` (random weights drawn with `spec.seed`; left out
    when `weights` is False, enough for `load_vlm_weights=False`), the processor and tokenizer files,
    and `retovla_tiny_vlm.json` recording the spec.
    """
    # transformers: loaded when a tiny VLM is built, not with the plugin
    from transformers import SmolVLMForConditionalGeneration, SmolVLMProcessor
    from transformers.models.smolvlm.image_processing_smolvlm import SmolVLMImageProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    if isinstance(spec, str):
        if spec not in PRESETS:
            raise ValueError(f"Unknown tiny VLM preset {spec!r}; known presets: {sorted(PRESETS)}.")
        spec = PRESETS[spec]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    tokenizer = train_tokenizer(spec.vocab_size)
    config = build_config(
        spec,
        vocab_size=spec.model_vocab_size or len(tokenizer),
        image_token_id=tokenizer.convert_tokens_to_ids(IMAGE_TOKENS["image_token"]),
        pad_token_id=tokenizer.pad_token_id,
    )

    if weights and spec.with_weights:
        generator_state = torch.random.get_rng_state()
        torch.manual_seed(spec.seed)
        try:
            model = SmolVLMForConditionalGeneration(config)
        finally:
            torch.random.set_rng_state(generator_state)
        model.save_pretrained(out)
    else:
        config.save_pretrained(out)

    image_processor = SmolVLMImageProcessor(
        do_resize=False,
        do_image_splitting=False,
        max_image_size={"longest_edge": spec.image_size},
        size={"longest_edge": spec.image_size},
    )
    processor = SmolVLMProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=spec.tokens_per_image,
    )
    processor.save_pretrained(out)
    (out / "retovla_tiny_vlm.json").write_text(json.dumps(asdict(spec), indent=2) + "\n")
    return out
