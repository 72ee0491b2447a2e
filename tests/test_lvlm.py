"""The `lvlm` hindsight speaker: the paper's prompt (Fig. `fig:prompt`), video parsing (Appendix
A.1), checkpoint checks, and generation on a tiny random Qwen2.5-VL built locally."""

from __future__ import annotations

import dataclasses
import json
from unittest import mock

import numpy as np
import pytest
from PIL import Image

from phinav_jax.speakers import lvlm
from phinav_jax.speakers.base import Request, SpeakStats, speak
from tests import houses
from tests.tiny_qwen import make_tiny_qwen

# The paper's sentences, typed from Fig. `fig:prompt` (not taken from the module).
PAPER_SYSTEM = "You are an intelligent assistant that describes videos accurately."
PAPER_TASK = ("Based strictly on the video sequence of the navigation path, generate a navigation "
              "instruction that best describes the path.")
PAPER_CONSTRAINTS = [
    "Grounding: Refer to visible objects and landmarks in the video.",
    "Style: Use natural and imperative language.",
    "Flow: Combine steps into one fluid paragraph; do not list actions.",
    ("Termination: The last sentence must include the word that commands termination of "
     "navigation (e.g., 'stop', 'wait')."),
    "Forbidden: Do not use meta-words (e.g., 'image', 'frame', 'camera').",
]
EXAMPLE = "Walk past the red sofa into the kitchen and stop next to the fridge."


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory) -> str:
    return make_tiny_qwen(tmp_path_factory.mktemp("tiny_qwen"))


@pytest.fixture(scope="module")
def house():
    return houses.two_room_house()


def _frames(rng, n, size=32):
    return rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def _request(house, rng, n=6, example=EXAMPLE, with_example=True):
    return Request(house=house, pose=np.zeros((n, 3), np.float32),
                   actions=np.ones(n, np.int32), example=example,
                   example_pose=np.zeros((5, 3), np.float32) if with_example else None,
                   frames=_frames(rng, n), example_frames=_frames(rng, 5) if with_example else None)


# --- prompt ---------------------------------------------------------------------------------------
def test_in_context_prompt_is_the_papers():
    text = lvlm.prompt_text("in_context", EXAMPLE)
    assert text.startswith(f"System: {PAPER_SYSTEM}\n")
    for sentence in [PAPER_TASK] + PAPER_CONSTRAINTS:
        assert text.count(sentence) == 2, sentence  # the example's and the main task's
    assert f"Generated Instruction: {EXAMPLE}" in text
    order = [text.index(s) for s in ("Expert-In-Context Example:", "{EXPERT_TRAJECTORY_VIDEO}",
                                     EXAMPLE, "Main Task:", "{ON_POLICY_TRAJECTORY_VIDEO}")]
    assert order == sorted(order)
    assert text.endswith("Generated Instruction:")  # left open for the model
    assert text.count("Generated Instruction:") == 2
    assert [name for name, _ in lvlm.CONSTRAINTS] == ["Grounding", "Style", "Flow",
                                                      "Termination", "Forbidden"]


def test_zero_shot_and_template_prompts():
    zs = lvlm.prompt_text("zero_shot", EXAMPLE)  # the example is ignored
    assert "Expert-In-Context" not in zs and "{EXPERT_TRAJECTORY_VIDEO}" not in zs
    assert EXAMPLE not in zs and "{ON_POLICY_TRAJECTORY_VIDEO}" in zs
    for sentence in [PAPER_SYSTEM, PAPER_TASK] + PAPER_CONSTRAINTS:
        assert zs.count(sentence) == 1, sentence
    assert lvlm.TEMPLATE not in zs and zs.endswith("Generated Instruction:")
    tp = lvlm.prompt_text("template")
    assert "Expert-In-Context" not in tp and lvlm.TEMPLATE in tp
    assert "stop at the <landmark>" in tp and tp.endswith("Generated Instruction:")
    assert tp.index(lvlm.TEMPLATE) < tp.index("Generated Instruction:")
    with pytest.raises(ValueError, match="example"):
        lvlm.prompt_text("in_context", None)
    with pytest.raises(ValueError, match="mode"):
        lvlm.prompt_text("few_shot", EXAMPLE)


def test_build_messages_order():
    msgs = lvlm.build_messages("in_context", EXAMPLE, 3, 2)
    assert [m["role"] for m in msgs] == ["system", "user"]
    assert msgs[0]["content"] == [{"type": "text", "text": PAPER_SYSTEM}]
    items = msgs[1]["content"]
    kinds = ["image" if it["type"] == "image" else it["text"] for it in items]
    main = next(i for i, k in enumerate(kinds) if k != "image" and "Main Task:" in k)
    assert [i for i, k in enumerate(kinds) if k == "image"] == [1, 2, 3, main + 1, main + 2]
    assert EXAMPLE in kinds[4] and kinds[0].startswith("Expert-In-Context Example:")
    # The text items joined, images as placeholders, are prompt_text's user part.
    joined = "".join(it.get("text", "#") for it in items).replace("###", lvlm.EXPERT_VIDEO)
    assert joined.replace("##", lvlm.ON_POLICY_VIDEO) == lvlm.prompt_text(
        "in_context", EXAMPLE).split("\n\n", 1)[1]
    zs = lvlm.build_messages("zero_shot", None, 0, 4)[1]["content"]
    assert sum(it["type"] == "image" for it in zs) == 4 and zs[0]["text"].startswith("Main Task:")
    vid = lvlm.build_messages("in_context", EXAMPLE, 3, 2, video=True)[1]["content"]
    assert [it["type"] for it in vid] == ["text", "video", "text", "video", "text"]
    with pytest.raises(ValueError, match="frame"):
        lvlm.build_messages("zero_shot", None, 0, 0)


# --- video parsing -------------------------------------------------------------------------------
def test_parse_video_mono():
    rng = np.random.default_rng(0)
    frames = _frames(rng, 9, 224)
    out = lvlm.parse_video(frames, "mono")
    assert len(out) == 5 and all(im.size == (300, 300) and im.mode == "RGB" for im in out)
    last = Image.fromarray(frames[8]).resize((300, 300), Image.BICUBIC)
    assert np.array_equal(np.asarray(out[-1]), np.asarray(last))
    assert len(lvlm.parse_video(_frames(rng, 10), "mono")) == 6  # 0, 2, 4, 6, 8 and the stop, 9
    assert len(lvlm.parse_video(_frames(rng, 1), "mono")) == 1
    # Evenly capped at max_frames, the first and last steps kept.
    long = np.arange(100, dtype=np.uint8)[:, None, None, None] * np.ones((1, 4, 4, 3), np.uint8)
    capped = lvlm.parse_video(long, "mono", size=4, max_frames=8)
    firsts = [int(np.asarray(im)[0, 0, 0]) for im in capped]
    assert len(capped) == 8 and firsts[0] == 0 and firsts[-1] == 99 and firsts == sorted(firsts)
    assert len(lvlm.parse_video(long, "mono", size=4, max_frames=None)) == 51


def test_parse_video_pano():
    n, h, w = 3, 6, 5
    frames = np.zeros((n, 4, h, w, 3), np.uint8)
    for v in range(4):  # env views: 0 front, 1 left (90 deg ccw), 2 back, 3 right
        frames[:, v] = 10 * (v + 1)
    out = lvlm.parse_video(frames, "pano")  # every step, no stride, views kept at their size
    assert len(out) == n and all(im.size == (4 * w, h) for im in out)
    strip = np.asarray(out[0])
    assert [int(strip[0, k * w, 0]) for k in range(4)] == [20, 10, 40, 30]  # left front right back
    resized = lvlm.parse_video(frames, "pano", pano_size=8)
    assert resized[0].size == (32, 8)
    assert len(lvlm.parse_video(np.zeros((40, 4, h, w, 3), np.uint8), "pano", max_frames=32)) == 32


def test_parse_video_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="uint8"):
        lvlm.parse_video(_frames(rng, 3).astype(np.float32), "mono")
    with pytest.raises(ValueError, match=r"\[n, H, W, 3\]"):
        lvlm.parse_video(_frames(rng, 3)[..., :2], "mono")
    with pytest.raises(ValueError, match=r"\[n, H, W, 3\]"):
        lvlm.parse_video(np.zeros((3, 4, 8, 8, 3), np.uint8), "mono")
    with pytest.raises(ValueError, match=r"\[n, 4, H, W, 3\]"):
        lvlm.parse_video(np.zeros((3, 3, 8, 8, 3), np.uint8), "pano")
    with pytest.raises(ValueError, match="at least one"):
        lvlm.parse_video(np.zeros((0, 8, 8, 3), np.uint8), "mono")
    with pytest.raises(ValueError, match="views"):
        lvlm.parse_video(_frames(rng, 3), "stereo")


# --- config and loading --------------------------------------------------------------------------
def test_config_defaults_and_validation():
    cfg = lvlm.LVLMConfig()
    assert cfg.model == "Qwen/Qwen2.5-VL-7B-Instruct" and (cfg.every, cfg.frame_size) == (2, 300)
    assert cfg.generate_kwargs() == {"max_new_tokens": 160, "do_sample": True,
                                     "temperature": 0.75, "top_p": 0.9, "top_k": 50,
                                     "repetition_penalty": 1.1, "use_cache": True}
    for field, value in [("mode", "few_shot"), ("views", "stereo"), ("every", 0),
                         ("frame_size", -1), ("max_frames", 0), ("max_new_tokens", 0),
                         ("temperature", 0.0), ("top_p", 1.5), ("top_k", -1),
                         ("repetition_penalty", 0), ("device", "tpu"), ("dtype", "int8"),
                         ("frames_as", "gif"), ("model", ""), ("do_sample", "yes")]:
        with pytest.raises(ValueError, match=rf"LVLMConfig\.{field}.*{value!r}"):
            lvlm.LVLMConfig(**{field: value})
    lvlm.LVLMConfig(device="cuda:1", dtype="bfloat16", max_frames=None, pano_size=224)


def test_load_errors(tmp_path):
    missing = str(tmp_path / "no_such_model")
    with pytest.raises(FileNotFoundError, match="no_such_model"):
        lvlm.load(missing)
    with pytest.raises(FileNotFoundError, match="config.json"):
        lvlm.load(str(tmp_path))
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "clip"}))
    with pytest.raises(ValueError, match=r"config\.json.*model_type 'clip'"):
        lvlm.load(str(tmp_path))


def test_image_only_processor_matches_transformers(tiny_dir):
    """Our processor (used where torchvision is missing) gives what Qwen2_5_VLProcessor gives."""
    from transformers import Qwen2_5_VLProcessor
    from transformers.processing_utils import ProcessorMixin

    lite = lvlm.ImageOnlyProcessor.from_pretrained(tiny_dir)
    lite.tokenizer.padding_side = "left"
    # Qwen2_5_VLProcessor's constructor checks its (absent) video processor's class, which needs
    # torchvision; images never touch it.
    with mock.patch.object(ProcessorMixin, "check_argument_for_proper_class",
                           lambda self, name, arg: None):
        real = Qwen2_5_VLProcessor(image_processor=lite.image_processor, tokenizer=lite.tokenizer,
                                   video_processor=None, chat_template=lite.chat_template)
    msgs = [lvlm.build_messages("in_context", EXAMPLE, 2, 3), lvlm.build_messages("zero_shot",
                                                                                   None, 0, 1)]
    texts = [lite.apply_chat_template(m) for m in msgs]
    assert texts[0] == real.apply_chat_template(msgs[0], tokenize=False,
                                                add_generation_prompt=True)
    rng = np.random.default_rng(0)
    images = [Image.fromarray(rng.integers(0, 256, (300, 300 * (1 + i % 2), 3), dtype=np.uint8))
              for i in range(6)]
    ours = lite(text=texts, images=images)
    theirs = real(text=texts, images=images, padding=True, return_tensors="pt")
    assert set(ours.keys()) == set(theirs.keys())
    for key in theirs:
        assert (ours[key] == theirs[key]).all(), key


# --- the backend on the tiny model ----------------------------------------------------------------
def test_tiny_checkpoint_loads(tiny_dir):
    model, processor = lvlm.load(tiny_dir)
    assert model.config.model_type == "qwen2_5_vl" and not model.training
    assert processor.tokenizer.padding_side == "left"
    text = processor.apply_chat_template(lvlm.build_messages("zero_shot", None, 0, 1))
    assert text.startswith(f"<|im_start|>system\n{PAPER_SYSTEM}<|im_end|>\n<|im_start|>user\n")
    assert text.endswith("Generated Instruction:<|im_end|>\n<|im_start|>assistant\n")


def test_backend_generates_reproducibly(tiny_dir, house):
    cfg = lvlm.LVLMConfig(model=tiny_dir, max_new_tokens=8)
    backend = lvlm.lvlm_backend(cfg)
    assert backend.needs.frames and backend.needs.example_frames and backend.model is None  # loaded lazily
    rng = np.random.default_rng(3)
    reqs = [_request(house, rng, n=6), _request(house, rng, n=3, example="Go left and wait.")]
    a = backend(reqs, np.random.default_rng(0))
    assert len(a) == 2 and all(isinstance(t, str) for t in a)
    assert backend(reqs, np.random.default_rng(0)) == a
    assert backend.as_video is (lvlm.has_video_processor())
    text, videos = backend.prompt(reqs[0])
    assert [len(v) for v in videos] == [3, 4]  # 5 example steps -> 0, 2, 4; 6 steps -> 0, 2, 4, 5
    assert "Go left" not in text and EXAMPLE in text
    if not backend.as_video:
        assert text.count("<|image_pad|>") == 7 and "<|video_pad|>" not in text
    assert len({tuple(backend(reqs, np.random.default_rng(s))) for s in range(4)}) > 1  # sampled
    # Left padding: greedy texts of the batch are those of each request alone.
    greedy = lvlm.lvlm_backend(dataclasses.replace(cfg, do_sample=False, max_new_tokens=6))
    both = greedy(reqs, np.random.default_rng(0))
    assert both == [greedy([r], np.random.default_rng(0))[0] for r in reqs]
    # zero_shot needs no example; in_context without one fails (speak turns it into None).
    zs = lvlm.lvlm_backend(dataclasses.replace(cfg, mode="zero_shot"))
    out = zs([_request(house, rng, n=4, example=None, with_example=False)],
             np.random.default_rng(1))
    assert len(out) == 1 and isinstance(out[0], str)
    stats = SpeakStats()
    bad = _request(house, rng, n=4, with_example=False)
    assert speak(backend, [bad], np.random.default_rng(0), stats) == [None]
    assert stats.failures == 1
    with pytest.raises(ValueError, match="example_frames"):
        backend([bad], np.random.default_rng(0))
