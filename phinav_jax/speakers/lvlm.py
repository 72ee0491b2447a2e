"""The `lvlm` hindsight speaker (paper Sec. 3.3 and Appendix A): a pretrained Qwen-VL (the paper's
Qwen2.5-VL-7B-Instruct; Qwen2.5-VL-3B and Qwen3-VL-8B in its backbone ablation) watches the
executed path and writes I_H, prompted with one expert example (tau*, I*) in context.

Prompt (Fig. `fig:prompt`, verbatim): a system line, then one user turn holding
  Expert-In-Context Example:  Video (tau*'s frames), User Task, the five Constraints
                              (Grounding, Style, Flow, Termination, Forbidden),
                              Generated Instruction: I*
  Main Task:                  Video (the on-policy path's frames), the same User Task, the same
                              Constraints, and "Generated Instruction:" left open.
Modes (Table 4): `in_context` as above; `zero_shot` the Main Task alone; `template` the Main Task
with a fixed sentence template to fill in, as InstruGen's template prompting (Yan et al., 2024,
"InstruGen: Automatic Instruction Generation for Vision-and-Language Navigation via Large
Multimodal Models"); the template's wording here is ours.

Video parsing (Appendix A.1): monocular paths keep every second step (and the last step, so that
the stop is seen) resized to 300 x 300; panoramic paths keep every step, the four views
concatenated horizontally into one strip (`parse_video`). Sampling is the paper's
(do_sample, T = 0.75, top-p 0.9, top-k 50, repetition penalty 1.1, KV cache).

Frames go to the model as a video where the processor has a video processor, else as a list of
images, one per frame: transformers' Qwen-VL video processors need torchvision, and without it
`AutoProcessor` cannot build a Qwen-VL processor at all, so `load` then assembles
`ImageOnlyProcessor` (the checkpoint's tokenizer, image processor and chat template).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
from collections.abc import Sequence

import numpy as np
from PIL import Image

from phinav_jax.speakers.base import Request, SpeakerNeeds

MODES = ("in_context", "zero_shot", "template")
VIEWS = ("mono", "pano")
DEVICES = ("cpu", "cuda", "auto")
DTYPES = ("float32", "bfloat16", "float16", "auto")
FRAMES_AS = ("auto", "images", "video")
MODEL_TYPES = ("qwen2_vl", "qwen2_5_vl", "qwen3_vl")

# --- the prompt (paper Fig. `fig:prompt`; LaTeX quotes `stop' written as ASCII 'stop') ----------
SYSTEM = "You are an intelligent assistant that describes videos accurately."
USER_TASK = ("Based strictly on the video sequence of the navigation path, generate a navigation "
             "instruction that best describes the path.")
CONSTRAINTS = (
    ("Grounding", "Refer to visible objects and landmarks in the video."),
    ("Style", "Use natural and imperative language."),
    ("Flow", "Combine steps into one fluid paragraph; do not list actions."),
    ("Termination", ("The last sentence must include the word that commands termination of "
                     "navigation (e.g., 'stop', 'wait').")),
    ("Forbidden", "Do not use meta-words (e.g., 'image', 'frame', 'camera')."),
)
EXAMPLE_HEADER = "Expert-In-Context Example:"
MAIN_HEADER = "Main Task:"
ANSWER = "Generated Instruction:"
EXPERT_VIDEO = "{EXPERT_TRAJECTORY_VIDEO}"
ON_POLICY_VIDEO = "{ON_POLICY_TRAJECTORY_VIDEO}"
# The `template` mode's fixed frame (InstruGen-style template prompting; our wording).
TEMPLATE_TASK = ("Fill in the template below: replace every <...> slot with what the video shows, "
                 "repeat its middle sentence once for each turn along the path, and keep all "
                 "other words as they are.")
TEMPLATE = ("Walk <direction> past the <landmark> into the <room>. Turn <left or right> at the "
            "<landmark> and walk past the <landmark>. Then stop at the <landmark>.")

# The four panorama views (env order: 0/90/180/270 deg of counter-clockwise yaw, i.e. front, left,
# back, right) laid out left to right as one 360-degree strip around the forward view: left,
# front, right, back. Adjacent views share an edge (the strip turns clockwise going right).
PANO_ORDER = (1, 0, 3, 2)
VIDEO_FPS = 2.0  # nominal frame rate given to a video processor (Qwen-VL's default sampling rate)


@dataclasses.dataclass(frozen=True)
class LVLMConfig:
    model: str = "Qwen/Qwen2.5-VL-7B-Instruct"  # a local checkpoint directory or a hub id
    mode: str = "in_context"
    views: str = "mono"
    every: int = 2  # monocular frame stride (Appendix A.1); panoramic paths keep every step
    frame_size: int = 300  # monocular frames are resized to frame_size x frame_size
    pano_size: int | None = None  # panoramic view side; None keeps the rendered size (224 -> 896)
    max_frames: int | None = 32  # per video after the stride, evenly subsampled beyond (None: all)
    max_new_tokens: int = 160
    do_sample: bool = True
    temperature: float = 0.75
    top_p: float = 0.9
    top_k: int = 50
    repetition_penalty: float = 1.1
    use_cache: bool = True
    device: str = "cpu"  # "cpu", "cuda", "cuda:N" or "auto" (cuda when available)
    dtype: str = "float32"
    frames_as: str = "auto"  # "auto": a video where the processor can, else images

    def __post_init__(self):
        def bad(name, expected):
            raise ValueError(f"LVLMConfig.{name} must be {expected}, got {getattr(self, name)!r}")

        if not isinstance(self.model, str) or not self.model.strip():
            bad("model", "a checkpoint directory or hub id")
        for name, allowed in (("mode", MODES), ("views", VIEWS), ("dtype", DTYPES),
                              ("frames_as", FRAMES_AS)):
            if getattr(self, name) not in allowed:
                bad(name, f"one of {allowed}")
        if not (self.device in DEVICES or (isinstance(self.device, str)
                                           and self.device.startswith("cuda:")
                                           and self.device[5:].isdigit())):
            bad("device", f"one of {DEVICES} or 'cuda:N'")
        for name in ("every", "frame_size", "max_new_tokens"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(name, "an int >= 1")
        for name in ("pano_size", "max_frames"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                bad(name, "None or an int >= 1")
        if isinstance(self.top_k, bool) or not isinstance(self.top_k, int) or self.top_k < 0:
            bad("top_k", "an int >= 0")
        if not (isinstance(self.temperature, (int, float)) and self.temperature > 0):
            bad("temperature", "a number > 0")
        if not (isinstance(self.top_p, (int, float)) and 0 < self.top_p <= 1):
            bad("top_p", "in (0, 1]")
        if not (isinstance(self.repetition_penalty, (int, float))
                and self.repetition_penalty > 0):
            bad("repetition_penalty", "a number > 0")
        for name in ("do_sample", "use_cache"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "a bool")

    def generate_kwargs(self) -> dict:
        """The `generate` sampling arguments (Appendix A.2)."""
        return {"max_new_tokens": self.max_new_tokens, "do_sample": self.do_sample,
                "temperature": float(self.temperature), "top_p": float(self.top_p),
                "top_k": self.top_k, "repetition_penalty": float(self.repetition_penalty),
                "use_cache": self.use_cache}


# --- prompt building -----------------------------------------------------------------------------
def _task_block(template: bool) -> str:
    """The bullets after a Video bullet: User Task, Constraints (and the template)."""
    lines = [f"- User Task: {USER_TASK}", "- Constraints:"]
    lines += [f"  - {name}: {text}" for name, text in CONSTRAINTS]
    if template:
        lines += [f"- Template Task: {TEMPLATE_TASK}", f"- Template: {TEMPLATE}"]
    return "\n".join(lines)


def _segments(mode: str, example_text: str | None) -> list[str | tuple[str]]:
    """The user turn as texts and video markers: ("example",) and ("main",)."""
    if mode not in MODES:
        raise ValueError(f"unknown speaker mode {mode!r}; expected one of {MODES}")
    out: list[str | tuple[str]] = []
    if mode == "in_context":
        if not isinstance(example_text, str) or not example_text.strip():
            raise ValueError("the in_context prompt needs the expert example's instruction, got "
                             f"{example_text!r}")
        out += [f"{EXAMPLE_HEADER}\n- Video: ", ("example",),
                f"\n{_task_block(False)}\n- {ANSWER} {example_text.strip()}\n\n"]
    out += [f"{MAIN_HEADER}\n- Video: ", ("main",),
            f"\n{_task_block(mode == 'template')}\n- {ANSWER}"]
    return out


def build_messages(mode: str, example_text: str | None, n_example_frames: int, n_frames: int,
                   video: bool = False) -> list[dict]:
    """The prompt in HF chat format: a system message, then one user message whose content is
    text items with, in place of each video, `n_*_frames` {"type": "image"} items (or one
    {"type": "video"} item where `video`). `zero_shot` and `template` ignore the example."""
    if mode == "in_context" and n_example_frames < 1:
        raise ValueError(f"the in_context prompt needs >= 1 example frame, got {n_example_frames}")
    if n_frames < 1:
        raise ValueError(f"the prompt needs >= 1 on-policy frame, got {n_frames}")
    content: list[dict] = []
    for seg in _segments(mode, example_text):
        if isinstance(seg, str):
            if content and content[-1]["type"] == "text":  # one text item between videos
                content[-1]["text"] += seg
            else:
                content.append({"type": "text", "text": seg})
        elif video:
            content.append({"type": "video"})
        else:
            n = n_example_frames if seg[0] == "example" else n_frames
            content += [{"type": "image"} for _ in range(n)]
    return [{"role": "system", "content": [{"type": "text", "text": SYSTEM}]},
            {"role": "user", "content": content}]


def prompt_text(mode: str, example_text: str | None = None) -> str:
    """The whole prompt as plain text, each video as {EXPERT_TRAJECTORY_VIDEO} or
    {ON_POLICY_TRAJECTORY_VIDEO} (for tests and docs)."""
    parts = [s if isinstance(s, str) else (EXPERT_VIDEO if s[0] == "example" else ON_POLICY_VIDEO)
             for s in _segments(mode, example_text)]
    return f"System: {SYSTEM}\n\n" + "".join(parts)


# --- video parsing -------------------------------------------------------------------------------
def _keep(n: int, every: int, max_frames: int | None) -> np.ndarray:
    """Step indices kept of n: every `every`-th from 0 plus the last, then at most `max_frames`
    evenly spread over those (first and last kept)."""
    idx = list(range(0, n, every))
    if idx[-1] != n - 1:
        idx.append(n - 1)
    idx = np.asarray(idx)
    if max_frames is not None and len(idx) > max_frames:
        idx = idx[np.round(np.linspace(0, len(idx) - 1, max_frames)).astype(int)]
    return idx


def parse_video(frames, views: str, every: int = 2, size: int = 300,
                max_frames: int | None = 32, pano_size: int | None = None) -> list[Image.Image]:
    """A path's observations as the speaker's video frames.

    mono: `frames` [n, H, W, 3] u8 -> every `every`-th step and the last one (the stop must be
          seen), each resized to `size` x `size` (Appendix A.1: 224 -> 300).
    pano: `frames` [n, 4, H, W, 3] u8 (env views at 0/90/180/270 deg) -> every step, the views in
          PANO_ORDER (left, front, right, back) side by side: [H, 4W] per step, i.e. kept at
          their rendered size as in the paper (224 x 896); `pano_size` resizes each view to
          pano_size x pano_size first.
    At most `max_frames` frames (evenly spread, first and last kept) per video.
    """
    arr = np.asarray(frames)
    if arr.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got dtype {arr.dtype}")
    if views not in VIEWS:
        raise ValueError(f"views must be one of {VIEWS}, got {views!r}")
    if views == "mono" and (arr.ndim != 4 or arr.shape[-1] != 3):
        raise ValueError(f"mono frames must be [n, H, W, 3], got shape {arr.shape}")
    if views == "pano" and (arr.ndim != 5 or arr.shape[1] != 4 or arr.shape[-1] != 3):
        raise ValueError(f"pano frames must be [n, 4, H, W, 3], got shape {arr.shape}")
    if arr.shape[0] < 1 or 0 in arr.shape:
        raise ValueError(f"frames must hold at least one non-empty step, got shape {arr.shape}")
    if every < 1 or size < 1 or (max_frames is not None and max_frames < 1):
        raise ValueError(f"every, size and max_frames must be >= 1, got {every}, {size}, "
                         f"{max_frames}")
    n = arr.shape[0]
    if views == "mono":
        return [Image.fromarray(arr[i]).resize((size, size), Image.BICUBIC)
                for i in _keep(n, every, max_frames)]
    out = []
    for i in _keep(n, 1, max_frames):
        tiles = [Image.fromarray(arr[i, v]) for v in PANO_ORDER]  # each [H, W, 3]
        if pano_size is not None:
            tiles = [t.resize((pano_size, pano_size), Image.BICUBIC) for t in tiles]
        out.append(Image.fromarray(np.concatenate([np.asarray(t) for t in tiles], axis=1)))
    return out  # each [H, 4W, 3]


# --- loading -------------------------------------------------------------------------------------
def _looks_local(model: str) -> bool:
    return model.startswith(("/", ".", "~")) or os.path.exists(model)


def check_checkpoint(model: str) -> None:
    """For a local checkpoint: FileNotFoundError where it or its config.json is missing,
    ValueError where config.json's `model_type` is not a supported Qwen-VL."""
    if not _looks_local(model):
        return
    path = os.path.expanduser(model)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"LVLM checkpoint directory {model!r} does not exist")
    cfg = os.path.join(path, "config.json")
    if not os.path.isfile(cfg):
        raise FileNotFoundError(f"LVLM checkpoint {model!r} has no config.json ({cfg})")
    with open(cfg) as f:
        model_type = json.load(f).get("model_type")
    if model_type not in MODEL_TYPES:
        raise ValueError(f"{cfg}: model_type {model_type!r} is not a supported LVLM; expected "
                         f"one of {MODEL_TYPES}")


def has_video_processor() -> bool:
    """transformers' Qwen-VL video processors (and so `AutoProcessor` for Qwen-VL) need
    torchvision."""
    return importlib.util.find_spec("torchvision") is not None


class ImageOnlyProcessor:
    """A Qwen-VL processor without video: the checkpoint's tokenizer, image processor and chat
    template, doing what `Qwen2_5_VLProcessor.__call__` does for text and images (each
    <|image_pad|> expanded to the image's grid_t * grid_h * grid_w / merge_size**2 tokens, and the
    modality ids `mm_token_type_ids` that M-RoPE needs)."""

    video_processor = None

    def __init__(self, tokenizer, image_processor, chat_template: str | None):
        self.tokenizer = tokenizer
        self.image_processor = image_processor
        self.chat_template = chat_template or getattr(tokenizer, "chat_template", None)
        self.image_token = getattr(tokenizer, "image_token", None) or "<|image_pad|>"
        self.image_token_id = tokenizer.convert_tokens_to_ids(self.image_token)
        self.video_token_id = tokenizer.convert_tokens_to_ids("<|video_pad|>")

    @classmethod
    def from_pretrained(cls, model: str, **kwargs) -> ImageOnlyProcessor:
        from transformers import AutoImageProcessor, AutoTokenizer
        from transformers.utils import cached_file

        tokenizer = AutoTokenizer.from_pretrained(model, **kwargs)
        image_processor = AutoImageProcessor.from_pretrained(model, **kwargs)
        template = None
        for name in ("chat_template.jinja", "chat_template.json"):
            path = cached_file(model, name, _raise_exceptions_for_missing_entries=False,
                               _raise_exceptions_for_connection_errors=False)
            if path:
                with open(path) as f:
                    text = f.read()
                template = json.loads(text)["chat_template"] if name.endswith(".json") else text
                break
        if template is None and getattr(tokenizer, "chat_template", None) is None:
            raise ValueError(f"LVLM checkpoint {model!r} has no chat template")
        return cls(tokenizer, image_processor, template)

    def apply_chat_template(self, messages, tokenize: bool = False,
                            add_generation_prompt: bool = True, **kwargs) -> str:
        return self.tokenizer.apply_chat_template(
            messages, chat_template=self.chat_template, tokenize=tokenize,
            add_generation_prompt=add_generation_prompt, **kwargs)

    def __call__(self, text: list[str], images: list[Image.Image] | None = None,
                 padding: bool = True, return_tensors: str = "pt", **kwargs):
        import torch
        from transformers import BatchFeature

        text = list(text)
        data = {}
        if images:
            vis = self.image_processor(images=images, return_tensors="pt")
            data.update(vis)
            merge = self.image_processor.merge_size ** 2
            counts = iter((vis["image_grid_thw"].prod(-1) // merge).tolist())
            placeholder = "<|placeholder|>"
            for b, t in enumerate(text):
                while self.image_token in t:
                    t = t.replace(self.image_token, placeholder * next(counts), 1)
                text[b] = t.replace(placeholder, self.image_token)
            if next(counts, None) is not None:
                raise ValueError(f"more images ({len(images)}) than {self.image_token} in text")
        enc = self.tokenizer(text, padding=padding, return_tensors=return_tensors)
        data.update(enc)
        ids = enc["input_ids"]
        data["mm_token_type_ids"] = ((ids == self.image_token_id).to(torch.int64)
                                     + 2 * (ids == self.video_token_id).to(torch.int64))
        return BatchFeature(data=data, tensor_type=return_tensors)

    def batch_decode(self, *args, **kwargs):
        return self.tokenizer.batch_decode(*args, **kwargs)


def _torch_device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def load(model: str = LVLMConfig.model, device: str = "cpu", dtype: str = "float32"):
    """(model, processor) of a Qwen-VL checkpoint (local directory or hub id), eval mode."""
    import torch
    from transformers import AutoModelForImageTextToText, AutoProcessor

    check_checkpoint(model)
    path = os.path.expanduser(model) if _looks_local(model) else model
    if has_video_processor():
        processor = AutoProcessor.from_pretrained(path, trust_remote_code=False)
    else:
        processor = ImageOnlyProcessor.from_pretrained(path, trust_remote_code=False)
    processor.tokenizer.padding_side = "left"
    torch_dtype = dtype if dtype == "auto" else getattr(torch, dtype)
    net = AutoModelForImageTextToText.from_pretrained(path, dtype=torch_dtype,
                                                      trust_remote_code=False)
    model_type = getattr(net.config, "model_type", None)
    if model_type not in MODEL_TYPES:
        raise ValueError(f"{model}: model_type {model_type!r} is not a supported LVLM; expected "
                         f"one of {MODEL_TYPES}")
    return net.to(_torch_device(device)).eval(), processor


# --- the backend ---------------------------------------------------------------------------------
class LVLMBackend:
    """`speakers.base.Backend` of an LVLM; loads the model on first use."""

    # in context, the expert example's video is in the prompt too
    needs = SpeakerNeeds(frames=True, example_frames=True)

    def __init__(self, config: LVLMConfig):
        self.config = config
        self.model = None
        self.processor = None
        self.as_video = False

    def _load(self):
        if self.model is None:
            cfg = self.config
            self.model, self.processor = load(cfg.model, cfg.device, cfg.dtype)
            can_video = getattr(self.processor, "video_processor", None) is not None
            if cfg.frames_as == "video" and not can_video:
                raise ValueError(f"LVLMConfig.frames_as 'video' needs a video processor (and "
                                 f"torchvision); {cfg.model!r} has none here")
            self.as_video = cfg.frames_as == "video" or (cfg.frames_as == "auto" and can_video)

    def videos(self, req: Request) -> tuple[list[Image.Image] | None, list[Image.Image]]:
        """The example's and the on-policy path's frames (the example's None unless
        in_context)."""
        cfg = self.config
        if req.frames is None:
            raise ValueError("the lvlm speaker needs the executed path's frames (Request.frames)")

        def parse(frames):
            return parse_video(frames, cfg.views, cfg.every, cfg.frame_size, cfg.max_frames,
                               cfg.pano_size)

        example = None
        if cfg.mode == "in_context":
            if req.example_frames is None or not req.example:
                raise ValueError("the in_context lvlm speaker needs the expert example's "
                                 "instruction and frames (Request.example, .example_frames)")
            example = parse(req.example_frames)
        return example, parse(req.frames)

    def prompt(self, req: Request) -> tuple[str, list[list[Image.Image]]]:
        """The chat-templated prompt text of one request and its videos, in prompt order."""
        example, main = self.videos(req)
        videos = [main] if example is None else [example, main]
        messages = build_messages(self.config.mode, req.example, len(example or ()), len(main),
                                  video=self.as_video)
        text = self.processor.apply_chat_template(messages, tokenize=False,
                                                  add_generation_prompt=True)
        return text, videos

    def __call__(self, requests: Sequence[Request], rng: np.random.Generator) -> list[str | None]:
        import torch

        if not requests:
            return []
        self._load()
        texts, videos = [], []
        for req in requests:
            t, v = self.prompt(req)
            texts.append(t)
            videos += v
        if self.as_video:
            from transformers.video_utils import VideoMetadata

            meta = [VideoMetadata(total_num_frames=len(v), fps=VIDEO_FPS,
                                  frames_indices=list(range(len(v)))) for v in videos]
            inputs = self.processor(text=texts, videos=videos, video_metadata=meta,
                                    do_sample_frames=False, padding=True, return_tensors="pt")
        else:
            images = [im for v in videos for im in v]
            inputs = self.processor(text=texts, images=images, padding=True, return_tensors="pt")
        dtype = self.model.dtype
        device = self.model.device

        def move(k, v):  # pixels in the model's dtype, the rest (ids, grids) as they are
            if not isinstance(v, torch.Tensor):
                return v
            return v.to(device, dtype) if k.startswith("pixel_values") else v.to(device)

        inputs = {k: move(k, v) for k, v in inputs.items()}
        torch.manual_seed(int(rng.integers(2**31)))
        tok = self.processor.tokenizer
        with torch.inference_mode():
            out = self.model.generate(**inputs, **self.config.generate_kwargs(),
                                      pad_token_id=tok.pad_token_id)
        new = out[:, inputs["input_ids"].shape[1]:]  # [B, new tokens] (left padding)
        return [t.strip() for t in tok.batch_decode(new, skip_special_tokens=True)]


def lvlm_backend(config: LVLMConfig) -> LVLMBackend:
    """The LVLM as a `speakers.base.Backend` (it reads the paths' frames). A local checkpoint
    that is missing or of another architecture is refused here, before a run starts; the
    weights load on the first call."""
    check_checkpoint(config.model)
    return LVLMBackend(config)
