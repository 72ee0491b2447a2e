"""hf_clip: a pretrained CLIP (transformers' `CLIPModel`, from a local folder) as the frame encoder
f and the text encoder g of TIAW (paper Sec. 3.4, Eqs. 2-4), and the TIAW weight lambda of a
batch of hindsight pairs (Eqs. 2-5, `phinav_jax.scoring.tiaw`).

The encoders run in torch on the host (eval mode, no gradients); `tiaw` runs jitted and `vmap`ped
over the batch. Conventions:

* embeddings are CLIP's projected features (`get_image_features`, `get_text_features`),
  L2-normalised as `CLIPModel.forward` does before its logits (and as `navclip` does), so that the
  frame mean of Eq. 2 weighs every frame alike whatever its feature norm; `tiaw` takes cosines
  itself, so only that mean depends on this choice;
* a text longer than the text model's `max_position_embeddings` (77 for OpenAI's CLIP) is cut
  there, its end-of-text token kept (CLIP pools at it), and counted;
* frames go through the checkpoint's `CLIPImageProcessor` settings, run by the PIL backend
  (`CLIPImageProcessorPil`: resize the short side, centre-crop, normalise).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from phinav_jax.scoring.tiaw import TIAWScores, batched_tiaw

CONFIG_FILE = "config.json"
PREPROCESSOR_FILE = "preprocessor_config.json"
TOKENIZER_FILES = (("tokenizer.json",), ("vocab.json", "merges.txt"))  # either set suffices


@dataclasses.dataclass
class HFClip:
    """A loaded CLIP: `embed_frames`, `embed_text` and `score`. Build with `load`."""

    model: Any  # transformers.CLIPModel, eval mode
    tokenizer: Any  # its tokenizer (CLIPTokenizer)
    image_processor: Any  # transformers.CLIPImageProcessorPil
    device: str = "cpu"
    batch_size: int = 64  # frames or texts per forward pass

    @property
    def embed_dim(self) -> int:
        """D, the joint embedding space (`projection_dim`)."""
        return int(self.model.config.projection_dim)

    @property
    def max_text_tokens(self) -> int:
        """The most tokens the text model reads, BOS and EOS included."""
        return int(self.model.config.text_config.max_position_embeddings)

    def embed_frames(self, rgb: np.ndarray) -> np.ndarray:
        """f(v): uint8 RGB frames [N, H, W, 3] -> unit-norm embeddings [N, D] f32."""
        import torch

        rgb = np.asarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"embed_frames wants uint8 frames [N, H, W, 3], got {rgb.dtype} "
                             f"{rgb.shape}")
        out = [np.zeros((0, self.embed_dim), np.float32)]
        with torch.inference_mode():
            for s in range(0, len(rgb), self.batch_size):
                pixels = self.image_processor(images=list(rgb[s: s + self.batch_size]),
                                              input_data_format="channels_last",
                                              return_tensors="pt")["pixel_values"]
                pixels = pixels.to(self.device, dtype=self.model.dtype)
                out.append(_unit(_features(self.model.get_image_features(pixel_values=pixels))))
        return np.concatenate(out)

    def embed_text(self, texts: Sequence[str]) -> tuple[np.ndarray, int]:
        """g(text): unit-norm embeddings [N, D] f32 of `texts`, and how many of them were longer
        than `max_text_tokens` (and so truncated)."""
        import torch

        texts = list(texts)
        if not all(isinstance(t, str) for t in texts):
            raise TypeError("embed_text wants a list of strings")
        if not texts:
            return np.zeros((0, self.embed_dim), np.float32), 0
        limit = self.max_text_tokens
        lengths = [len(ids) for ids in self.tokenizer(texts, verbose=False)["input_ids"]]
        truncated = sum(n > limit for n in lengths)
        out = [np.zeros((0, self.embed_dim), np.float32)]
        with torch.inference_mode():
            for s in range(0, len(texts), self.batch_size):
                enc = self.tokenizer(texts[s: s + self.batch_size], padding=True, truncation=True,
                                     max_length=limit, return_tensors="pt")
                feats = self.model.get_text_features(
                    input_ids=enc["input_ids"].to(self.device),
                    attention_mask=enc["attention_mask"].to(self.device))
                out.append(_unit(_features(feats)))
        return np.concatenate(out), int(truncated)

    def score(self, frames: np.ndarray, frame_mask: np.ndarray, sentences: Sequence[str],
              landmarks: Sequence[Sequence[str]], max_landmarks: int) -> dict[str, Any]:
        """TIAW of B trajectory-instruction pairs (Eqs. 2-5).

        Args:
          frames: [B, T, H, W, 3] uint8, each trajectory's frames (padded to T); or
            [B, T, V, H, W, 3], V views a step (panoramic), a step's embedding then being the
            normalised mean of its views' embeddings.
          frame_mask: [B, T] bool, the valid frames; only those are embedded. A row with none
            scores 0 (coarse, fine and lambda).
          sentences: B instructions I_H.
          landmarks: B tuples of landmark phrases M of each instruction; the first
            `max_landmarks` are used. With none, S_fine = 0.
          max_landmarks: M, the landmark axis the batch is padded to (>= 1).

        Returns:
          `lambda`: [B] f32 Eq. 7's weight (`tiaw.batched_tiaw`: non-finite -> 0, clipped at
          0); `tiaw`, `coarse`, `fine`: [B] f32 as computed (non-finite values left as they are);
          `truncated`: how many sentences were cut at `max_text_tokens`;
          `landmarks_truncated`: the same for the (distinct) landmark phrases.
        """
        frames, frame_mask = np.asarray(frames), np.asarray(frame_mask, bool)
        if frames.ndim not in (5, 6) or frames.shape[-1] != 3:
            raise ValueError(f"frames must be [B, T, H, W, 3] or [B, T, V, H, W, 3], got "
                             f"{frames.shape}")
        b, t = frames.shape[:2]
        if frame_mask.shape != (b, t):
            raise ValueError(f"frame_mask must be {(b, t)}, got {frame_mask.shape}")
        if len(sentences) != b or len(landmarks) != b:
            raise ValueError(f"{b} trajectories but {len(sentences)} sentences and "
                             f"{len(landmarks)} landmark tuples")
        if max_landmarks < 1:
            raise ValueError(f"max_landmarks must be >= 1, got {max_landmarks}")
        d = self.embed_dim
        frame_emb = np.zeros((b, t, d), np.float32)
        valid = frames[frame_mask]  # [F, H, W, 3] or [F, V, H, W, 3]
        if valid.ndim == 4:
            frame_emb[frame_mask] = self.embed_frames(valid)
        else:  # each view alone (a centre crop would keep the middle of a joined panorama)
            views = self.embed_frames(valid.reshape(-1, *valid.shape[2:]))
            mean = views.reshape(*valid.shape[:2], d).mean(1)
            frame_emb[frame_mask] = mean / np.maximum(np.linalg.norm(mean, axis=1,
                                                                     keepdims=True), 1e-12)
        sentence_emb, truncated = self.embed_text(sentences)

        kept = [tuple(ls)[:max_landmarks] for ls in landmarks]
        phrases = sorted({p for ls in kept for p in ls})
        phrase_emb, marks_truncated = self.embed_text(phrases)
        row = {p: i for i, p in enumerate(phrases)}
        landmark_emb = np.zeros((b, max_landmarks, d), np.float32)
        landmark_mask = np.zeros((b, max_landmarks), bool)
        for i, ls in enumerate(kept):
            for j, p in enumerate(ls):
                landmark_emb[i, j], landmark_mask[i, j] = phrase_emb[row[p]], True

        scores = jax.tree.map(np.asarray, _scored(frame_emb, frame_mask, sentence_emb,
                                                   landmark_emb, landmark_mask))
        return {"lambda": scores.lam, "tiaw": scores.tiaw, "coarse": scores.coarse,
                "fine": scores.fine, "truncated": truncated,
                "landmarks_truncated": marks_truncated}


_scored: Callable[..., TIAWScores] = jax.jit(batched_tiaw)  # [B, T, D], ... -> TIAWScores [B]


def _features(out) -> Any:
    """The projected features of `get_*_features`: a tensor (transformers 4) or the
    `pooler_output` of the model output it returns (transformers 5)."""
    return out if hasattr(out, "norm") else out.pooler_output


def _unit(x) -> np.ndarray:
    x = x.float()
    return (x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)).cpu().numpy()


def check_directory(directory: str | Path) -> dict[str, Any]:
    """The parsed config.json of a local CLIP checkpoint folder, after checking the folder.

    Raises:
      FileNotFoundError: the folder, its config.json, its preprocessor_config.json or its
        tokenizer files (tokenizer.json, or vocab.json and merges.txt) are missing.
      ValueError: config.json is not JSON, or its `model_type` is not "clip".
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such directory (hf_clip loads a CLIP "
                                "checkpoint from a local folder only, never from the Hub)")
    config_path = directory / CONFIG_FILE
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: not found; {directory} is not a transformers "
                                "checkpoint folder (save_pretrained writes config.json)")
    try:
        config = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{config_path}: not valid JSON: {e}") from e
    model_type = config.get("model_type") if isinstance(config, dict) else None
    if model_type != "clip":
        found = (f"is {model_type!r}" if isinstance(config, dict) else
                 f"is missing (the file holds a JSON {type(config).__name__}, not an object)")
        raise ValueError(f"{config_path}: field 'model_type' {found}, expected 'clip' (hf_clip "
                         "needs a CLIPModel checkpoint)")
    if not (directory / PREPROCESSOR_FILE).is_file():
        raise FileNotFoundError(f"{directory / PREPROCESSOR_FILE}: not found; the checkpoint "
                                "needs its image processor settings")
    if not any(all((directory / f).is_file() for f in group) for group in TOKENIZER_FILES):
        raise FileNotFoundError(f"{directory}: no tokenizer files (tokenizer.json, or vocab.json "
                                "and merges.txt)")
    return config


def load(directory: str | Path, device: str = "cpu", batch_size: int = 64) -> HFClip:
    """A CLIP checkpoint from a local folder (`local_files_only=True`), in eval mode on `device`.

    Args:
      directory: a folder written by `save_pretrained` (model, tokenizer, image processor).
      device: a torch device ("cpu", "cuda").
      batch_size: frames or texts per forward pass.

    Raises:
      FileNotFoundError, ValueError: see `check_directory`.
    """
    check_directory(directory)
    from transformers import AutoTokenizer, CLIPImageProcessorPil, CLIPModel

    path = str(directory)
    model = CLIPModel.from_pretrained(path, local_files_only=True).to(device).eval()
    model.requires_grad_(False)
    tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
    image_processor = CLIPImageProcessorPil.from_pretrained(path, local_files_only=True)
    return HFClip(model=model, tokenizer=tokenizer, image_processor=image_processor,
                  device=device, batch_size=batch_size)
