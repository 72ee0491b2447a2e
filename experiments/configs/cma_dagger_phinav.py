"""CMA-D + Phi-Nav: DAgger whose buffer also gets a hindsight pair (poses, executed actions, I_H,
lambda) for every rollout (paper Sec. 3; L = L_expert + lambda L_hindsight, Eq. 7).

Defaults: the learned speaker in context, navclip scoring, TIAW with landmark nouns; train both
first:
  python -m experiments.train_navclip --data_dir=data/small --out=runs/navclip
  python -m experiments.train_speaker --data_dir=data/small --out=runs/speaker

  python -m experiments.train --config=experiments/configs/cma_dagger_phinav.py --workdir=runs/p
  ... --config.phinav.lambda_mode=fixed --config.phinav.fixed_lambda=0.1 --config.phinav.scorer=none
  ... --config.phinav.speaker=narrator  (privileged; or lvlm with --config.phinav.lvlm_model=DIR)
"""

from experiments.configs.common import base_config


def get_config(size: str = "small"):
    c = base_config(size)
    c.name = "cma_dagger_phinav"
    c.phinav.enabled = True
    c.phinav.speaker = "learned"
    return c
