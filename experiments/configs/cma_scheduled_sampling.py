"""CMA trained with scheduled sampling as ETPNav does: per-batch updates, the teacher ratio
0.75^(k+1) with k stepping every `decay_every` updates.

  python -m experiments.train --config=experiments/configs/cma_scheduled_sampling.py \
      --workdir=runs/cma_ss
"""

from experiments.configs.common import base_config


def get_config(size: str = "small"):
    c = base_config(size)
    c.name = "cma_scheduled_sampling"
    c.trainer.algorithm = "scheduled_sampling"
    return c
