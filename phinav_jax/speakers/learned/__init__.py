"""The `learned` hindsight speaker: a Speaker-Follower style encoder-decoder (Fried et al. 2018)
trained in-project on the train split's expert (path, instruction) pairs.

The paper's speaker is a zero-shot LVLM (Sec. 3.3); no LVLM weights can be downloaded here, so this
is the task-specific alternative that the paper argues against, trained from scratch:

* encoder (`model`): every `frame_stride`-th step of the path (and the last), at most `max_frames`
  of them (evenly spaced when there are more); each step is a small CNN's features of its RGB
  frame (the four views' concatenated for `pano`) concatenated with an embedding of the actions
  executed from that step up to the next kept one (an embedding bag: the per-action counts times
  an embedding table, so the turns of the skipped steps are not lost), then a bidirectional LSTM;
* expert-in-context conditioning, as the paper's prompt gives the expert example instruction I*:
  I*'s first `example_len` tokens through a bidirectional LSTM of their own (sharing the word
  embedding), whose states the decoder attends to beside the path's and whose mean, with an
  embedding of I*'s length bucket (`length_edges`), sets the decoder's initial state. Training
  (`data.training_examples`) gives each instruction as its example an instruction of another
  path in its length bucket (the style, not the content, to imitate), or none with probability
  `no_example_prob`. At inference `in_context` reads the sampled expert example, `zero_shot`
  none (all PAD and the "no example" bucket); `template` does not exist for this backend;
* decoder: an LSTM with (Luong) attention over the encoder states and input feeding.

Decoding (`decoding`) follows the paper's sampling settings (App. "Configuration of the HSA"):
repetition penalty 1.1 (as in HF transformers), then temperature 0.75, top-k 50 and nucleus top-p
0.9, in HF's order. PAD and BOS are never generated.

The package: `config` (the frozen, hashable `SpeakerConfig`), `data` (steps, `SpeakerData`,
batches), `model` (the flax module, `init`, `loss`), `decoding` (`sample`), `fit` (`fit`,
`generate`), `io` (`save` / `load` of a speaker folder), `backend` (`learned_backend`, a
`speakers.base.Backend`). The names below are its public API.
"""

from phinav_jax.speakers.learned.backend import LearnedSpeaker, check_mode, learned_backend
from phinav_jax.speakers.learned.config import (BOS, EOS, MODES, NUM_VIEWS, PAD, SAMPLING, UNK,
                                                VIEWS, SpeakerConfig, SpeakerFileError,
                                                length_bucket)
from phinav_jax.speakers.learned.data import (SpeakerData, action_counts, encode_example,
                                              example_ids, make_batch, pad_steps, prepare_steps,
                                              select_steps, speaker_data, target_tokens,
                                              training_examples)
from phinav_jax.speakers.learned.decoding import (apply_repetition_penalty, decode,
                                                  process_logits, sample, warp_logits)
from phinav_jax.speakers.learned.fit import TrainConfig, fit, generate, optimizer, train_step
from phinav_jax.speakers.learned.io import (CONFIG_FILE, PARAMS_FILE, VOCAB_FILE, check_vocab,
                                            load, save)
from phinav_jax.speakers.learned.model import Memory, Speaker, init, loss, num_params

__all__ = [
    "BOS", "CONFIG_FILE", "EOS", "MODES", "NUM_VIEWS", "PAD", "PARAMS_FILE", "SAMPLING", "UNK",
    "VIEWS", "VOCAB_FILE", "LearnedSpeaker", "Memory", "Speaker", "SpeakerConfig", "SpeakerData",
    "SpeakerFileError", "TrainConfig", "action_counts", "apply_repetition_penalty", "check_mode",
    "check_vocab", "decode", "encode_example", "example_ids", "fit", "generate", "init",
    "learned_backend", "length_bucket", "load", "loss", "make_batch", "num_params", "optimizer",
    "pad_steps", "prepare_steps", "process_logits", "sample", "save", "select_steps",
    "speaker_data", "target_tokens", "train_step", "training_examples", "warp_logits",
]
