"""A tiny random Qwen2.5-VL checkpoint on disk, for tests of the `lvlm` speaker (and others).

`make_tiny_qwen(directory)` writes what a real checkpoint directory holds (config.json, weights,
generation_config.json, tokenizer files, the image processor's preprocessor config and a chat
template), so that `phinav_jax.speakers.lvlm.load(directory)` runs the same code as for
Qwen/Qwen2.5-VL-7B-Instruct. Everything is built locally: the byte-level BPE tokenizer is trained
with `tokenizers` on a few hundred generated navigation sentences, the weights are random
(torch.manual_seed), and the image processor caps a frame at 56 x 56 pixels (a 300 x 300 frame is
4 x 4 patches of 14, i.e. 4 tokens after the 2 x 2 merge). Builds in a few seconds on a CPU.
"""

from __future__ import annotations

import itertools
import json
import os

# The special tokens of Qwen2.5-VL's tokenizer, in its order (ids 151643.. there, 0.. here).
SPECIAL_TOKENS = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
    "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
    "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>",
)

# Qwen2-VL's chat template (the same layout as the released checkpoints'): a default system turn,
# images and videos as <|vision_start|><|image_pad|><|vision_end|> (resp. <|video_pad|>).
CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}"
    "{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}"
    "{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}"
    "{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}"
    "{% endfor %}<|im_end|>\n{% endif %}{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

_VERBS = ("Walk", "Go", "Head", "Turn left and walk", "Turn right and go", "Exit", "Enter")
_PLACES = ("the kitchen", "the hallway", "the bedroom", "the living room", "the bathroom",
           "the stairs", "the dining table", "the sofa", "the fridge", "the red chair")
_ENDS = ("Stop next to the lamp.", "Wait by the door.", "Stop in front of the bed.",
         "Stop at the counter.")


def corpus() -> list[str]:
    """A few hundred navigation sentences (the tokenizer's training text), fixed order."""
    out = []
    for verb, a, b in itertools.product(_VERBS, _PLACES, _PLACES):
        if a != b:
            out.append(f"{verb} past {a} into {b}.")
    out += [f"{e} Do not use the image, frame or camera." for e in _ENDS]
    out += ["You are an intelligent assistant that describes videos accurately.",
            ("Based strictly on the video sequence of the navigation path, generate a "
             "navigation instruction that best describes the path."),
            "system user assistant 0123456789"]
    return out


def make_tokenizer():
    """A byte-level BPE (Qwen2's pre-tokenizer) trained here, wrapped as a Qwen2Tokenizer."""
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
    from transformers import Qwen2Tokenizer
    from transformers.models.qwen2.tokenization_qwen2 import PRETOKENIZE_REGEX

    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=600, special_tokens=list(SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  show_progress=False)
    tok.train_from_iterator(corpus(), trainer)
    extra = [t for t in SPECIAL_TOKENS if t not in ("<|endoftext|>", "<|im_end|>")]
    return Qwen2Tokenizer(tokenizer_object=tok, eos_token="<|im_end|>",
                          pad_token="<|endoftext|>", unk_token=None,
                          additional_special_tokens=extra, model_max_length=32768,
                          padding_side="left")


def make_tiny_qwen(directory: str | os.PathLike, seed: int = 0) -> str:
    """Writes a tiny random Qwen2.5-VL-Instruct-like checkpoint into `directory`; returns it."""
    import torch
    from transformers import (
        GenerationConfig,
        Qwen2_5_VLConfig,
        Qwen2_5_VLForConditionalGeneration,
        Qwen2VLImageProcessorPil,
    )

    directory = os.fspath(directory)
    os.makedirs(directory, exist_ok=True)
    tokenizer = make_tokenizer()
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    hidden, heads = 32, 2
    # head_dim = hidden / heads = 16: the text model's mrope_section sums to head_dim / 2.
    config = Qwen2_5_VLConfig(
        text_config={
            "vocab_size": len(tokenizer), "hidden_size": hidden, "intermediate_size": 64,
            "num_hidden_layers": 1, "num_attention_heads": heads, "num_key_value_heads": 1,
            "max_position_embeddings": 4096, "rope_parameters": {
                "rope_type": "default", "rope_theta": 1_000_000.0, "mrope_section": [2, 3, 3]},
            "bos_token_id": ids["<|endoftext|>"], "eos_token_id": ids["<|im_end|>"],
            "pad_token_id": ids["<|endoftext|>"]},
        vision_config={
            "depth": 1, "hidden_size": hidden, "intermediate_size": 64, "num_heads": heads,
            "patch_size": 14, "spatial_merge_size": 2, "temporal_patch_size": 2,
            "window_size": 56, "out_hidden_size": hidden, "fullatt_block_indexes": [0]},
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True,
    )
    torch.manual_seed(seed)
    model = Qwen2_5_VLForConditionalGeneration(config).eval()
    model.generation_config = GenerationConfig(
        bos_token_id=ids["<|endoftext|>"], eos_token_id=[ids["<|im_end|>"], ids["<|endoftext|>"]],
        pad_token_id=ids["<|endoftext|>"])
    model.save_pretrained(directory)
    # What Qwen2_5_VLProcessor.save_pretrained writes, written part by part: without torchvision
    # transformers cannot build a Qwen-VL processor (its video processor needs torchvision).
    tokenizer.save_pretrained(directory)
    image_processor = Qwen2VLImageProcessorPil(min_pixels=28 * 28, max_pixels=56 * 56,
                                               patch_size=14, temporal_patch_size=2, merge_size=2)
    image_processor.save_pretrained(directory)
    pre = os.path.join(directory, "preprocessor_config.json")
    with open(pre) as f:
        cfg = json.load(f)
    cfg["processor_class"] = "Qwen2_5_VLProcessor"
    with open(pre, "w") as f:
        json.dump(cfg, f, indent=2, sort_keys=True)
    with open(os.path.join(directory, "chat_template.json"), "w") as f:
        json.dump({"chat_template": CHAT_TEMPLATE}, f, indent=2)
    return directory
