"""A tiny random CLIP checkpoint on disk, laid out like a real one (config.json, model.safetensors,
vocab.json, merges.txt, tokenizer files, preprocessor_config.json), for `hf_clip` tests.

The tokenizer is CLIP's byte-level BPE: its vocabulary is built as CLIP's is (the 256 byte
symbols, the same with the end-of-word suffix "</w>", one token per merge, then <|startoftext|>
and <|endoftext|>), with merges learnt here by `tokenizers` from navigation sentences, so every
text encodes without an unknown token and <|endoftext|> has the largest id.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

EOW = "</w>"  # CLIP's end-of-word suffix
BOS, EOS = "<|startoftext|>", "<|endoftext|>"
MAX_TEXT_TOKENS = 16  # the text model's max_position_embeddings (CLIP's is 77)
IMAGE_SIZE = 32
NUM_MERGES = 160

VERBS = ("walk past", "go through", "turn left at", "turn right at", "stop next to", "wait by",
         "head towards", "exit", "enter", "continue past")
THINGS = ("the red armchair", "the sofa", "the kitchen counter", "the wooden table", "the bed",
          "the door", "the stairs", "the large mirror", "the plant", "the bathroom", "the fridge",
          "the white cabinet")
ENDS = ("", " and stop", " then wait", ", then turn left", " and go straight")


def bytes_to_unicode() -> dict[int, str]:
    """GPT-2's (and CLIP's) map of the 256 bytes to printable unicode symbols, in CLIP's order."""
    bs = (list(range(ord("!"), ord("~") + 1)) + list(range(ord("\xa1"), ord("\xac") + 1))
          + list(range(ord("\xae"), ord("\xff") + 1)))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, (chr(c) for c in cs)))


def navigation_sentences() -> list[str]:
    """A few hundred short instructions, the same at every call."""
    return [f"{v} {t}{e}" for v, t, e in itertools.product(VERBS, THINGS, ENDS)]


def learn_merges(sentences: list[str], num_merges: int = NUM_MERGES) -> list[tuple[str, str]]:
    """BPE merges learnt by `tokenizers` with CLIP's normaliser, pre-tokeniser and suffix."""
    from tokenizers import Regex, Tokenizer, models, normalizers, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE(end_of_word_suffix=EOW, continuing_subword_prefix="",
                               unk_token=EOS))
    tok.normalizer = normalizers.Sequence(
        [normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d"
                                   r"|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"),
                             behavior="removed", invert=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False)])
    alphabet = sorted(bytes_to_unicode().values())
    trainer = trainers.BpeTrainer(vocab_size=2 * len(alphabet) + num_merges,
                                  special_tokens=[BOS, EOS], initial_alphabet=alphabet,
                                  end_of_word_suffix=EOW, show_progress=False)
    tok.train_from_iterator(sentences, trainer)
    merges = json.loads(tok.to_str())["model"]["merges"]
    return [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in merges][:num_merges]


def clip_vocab(merges: list[tuple[str, str]]) -> dict[str, int]:
    """CLIP's vocabulary layout: bytes, bytes + "</w>", one token per merge, BOS, EOS."""
    symbols = list(bytes_to_unicode().values())
    tokens = symbols + [s + EOW for s in symbols] + ["".join(m) for m in merges] + [BOS, EOS]
    vocab: dict[str, int] = {}
    for t in tokens:
        vocab.setdefault(t, len(vocab))
    return vocab


def make_tiny_clip(directory: str | Path, seed: int = 0) -> str:
    """Writes a tiny random CLIP checkpoint into `directory` (created) and returns its path.

    Text: hidden 32, 2 layers, 2 heads, 16 positions; vision: hidden 32, 32x32 images of 8x8
    patches; a joint space of 16. The weights depend only on `seed`.
    """
    import torch
    from transformers import CLIPConfig, CLIPImageProcessorPil, CLIPModel, CLIPTokenizer

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    merges = learn_merges(navigation_sentences())
    vocab = clip_vocab(merges)
    (directory / "vocab.json").write_text(json.dumps(vocab, ensure_ascii=False))
    (directory / "merges.txt").write_text(
        "#version: 0.2\n" + "".join(f"{a} {b}\n" for a, b in merges))
    # vocab.json and merges.txt as a real checkpoint has them; tokenizer.json and
    # tokenizer_config.json from save_pretrained.
    CLIPTokenizer(vocab=vocab, merges=merges, model_max_length=MAX_TEXT_TOKENS).save_pretrained(
        str(directory))
    CLIPImageProcessorPil(size={"shortest_edge": IMAGE_SIZE},
                          crop_size={"height": IMAGE_SIZE, "width": IMAGE_SIZE}
                          ).save_pretrained(str(directory))
    config = CLIPConfig(
        text_config={"vocab_size": len(vocab), "hidden_size": 32, "intermediate_size": 64,
                     "num_hidden_layers": 2, "num_attention_heads": 2,
                     "max_position_embeddings": MAX_TEXT_TOKENS, "bos_token_id": vocab[BOS],
                     "eos_token_id": vocab[EOS], "pad_token_id": vocab[EOS]},
        vision_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
                       "num_attention_heads": 2, "image_size": IMAGE_SIZE, "patch_size": 8},
        projection_dim=16,
    )
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = CLIPModel(config)
    model.save_pretrained(str(directory))
    return str(directory)
