"""NavCLIP: the frame encoder f and the text encoder g of TIAW (paper Sec. 3.4, Eqs. 2-4).

The paper scores a hindsight pair with a pretrained CLIP; no CLIP weights can be downloaded here,
so this is a small dual encoder trained in-project, contrastively, on the dataset's own frames:

* frame <-> landmark phrase: frames rendered along the train split's ground-truth paths, each
  paired with a landmark phrase ("armchair", "orange armchair") that is truly in view (from the
  semantic and instance pixels); InfoNCE with in-batch negatives, where a phrase that is also
  visible in another frame of the batch is not a negative of that frame (multi-positive);
* trajectory <-> instruction: the mean frame embedding of a path against the embedding of one of
  its instructions (the S_coarse of Eq. 2), InfoNCE over the paths of the batch.

One text encoder serves both short landmark phrases and whole instructions. The modules, bottom
first: `model` (config, flax modules, the pure `init` / `embed_frames` / `embed_text`), `io`
(save, load), `data` (phrases and frames in view), `losses`, `training` (batches, `fit`),
`metrics` (retrieval). This package names their public API.
"""

from phinav_jax.scoring.navclip.data import (
    COLOUR_WORDS,
    FramePhraseData,
    Phrases,
    extra_house_data,
    frame_phrase_data,
    landmark_phrases,
    merge_frames,
    visible_phrases,
)
from phinav_jax.scoring.navclip.io import CONFIG_FILE, PARAMS_FILE, load, save
from phinav_jax.scoring.navclip.losses import (
    CALIBRATION_MARGINS,
    SIGMOID_CENTER,
    SIGMOID_SCALE,
    calibration_loss,
    contrastive_loss,
    loss,
    multi_positive_mask,
    sentence_sigmoid_loss,
)
from phinav_jax.scoring.navclip.metrics import retrieval_metrics
from phinav_jax.scoring.navclip.model import (
    PAD,
    PHRASE_LEN,
    NavCLIPConfig,
    NavCLIPFileError,
    Params,
    embed_frames,
    embed_frames_np,
    embed_text,
    embed_text_np,
    init,
    logit_scale,
    num_params,
)
from phinav_jax.scoring.navclip.training import (
    TrainConfig,
    category_mentions,
    fit,
    optimizer,
    sample_batch,
    swap_landmarks,
    train_step,
)

__all__ = [
    "CALIBRATION_MARGINS", "COLOUR_WORDS", "CONFIG_FILE", "PAD", "PARAMS_FILE", "PHRASE_LEN",
    "SIGMOID_CENTER", "SIGMOID_SCALE", "FramePhraseData", "NavCLIPConfig", "NavCLIPFileError",
    "Params", "Phrases", "TrainConfig", "calibration_loss", "category_mentions",
    "contrastive_loss", "embed_frames", "embed_frames_np", "embed_text", "embed_text_np",
    "extra_house_data", "fit", "frame_phrase_data", "init", "landmark_phrases", "load",
    "logit_scale", "loss", "merge_frames", "multi_positive_mask", "num_params", "optimizer",
    "retrieval_metrics", "sample_batch", "save", "sentence_sigmoid_loss", "swap_landmarks",
    "train_step", "visible_phrases",
]
