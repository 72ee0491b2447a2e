"""CMA-D: the CMA policy trained with DAgger (VLN-CE's CMA_DA setting), monocular RGB-D.

  python -m experiments.train --config=experiments/configs/cma_dagger.py --workdir=runs/cma_d
  python -m experiments.train --config=experiments/configs/cma_dagger.py:r2r --workdir=runs/r2r
"""

from experiments.configs.common import base_config


def get_config(size: str = "small"):
    c = base_config(size)
    c.name = "cma_dagger"
    return c
