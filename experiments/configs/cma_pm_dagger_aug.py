"""CMA-PM-D-A (VLN-CE's CMA_PM_DA_Aug): CMA with the progress monitor, trained with DAgger on the
train episodes plus the augmentation pairs `train_aug` (new paths in the train houses with
annotator instructions of another seed and persona mix: the stand-in for EnvDrop's speaker data).
The pairs are built into the dataset folder at the first run if absent.

  python -m experiments.train --config=experiments/configs/cma_pm_dagger_aug.py --workdir=runs/a
"""

from experiments.configs import cma_pm_dagger


def get_config(size: str = "small"):
    c = cma_pm_dagger.get_config(size)
    c.name = "cma_pm_dagger_aug"
    c.augment.enabled = True
    return c
