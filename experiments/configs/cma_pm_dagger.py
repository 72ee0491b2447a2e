"""CMA-PM-D: CMA with the progress monitor, trained with DAgger.

  python -m experiments.train --config=experiments/configs/cma_pm_dagger.py --workdir=runs/cma_pm_d
"""

from experiments.configs.common import base_config


def get_config(size: str = "small"):
    c = base_config(size)
    c.name = "cma_pm_dagger"
    c.policy.use_progress_monitor = True
    c.trainer.progress_weight = 1.0  # VLN-CE's PROGRESS_MONITOR alpha
    return c
