"""CMA with scheduled sampling + Phi-Nav: the three-stage cycle on every batch (paper Sec. 3, as
for ETPNav): roll out with the decaying teacher ratio, write and score a hindsight instruction for
each executed path, then one update on L = L_expert + lambda L_hindsight (Eq. 7).

  python -m experiments.train --config=experiments/configs/cma_scheduled_sampling_phinav.py \
      --workdir=runs/cma_ss_phinav
"""

from experiments.configs.cma_scheduled_sampling import get_config as baseline


def get_config(size: str = "small"):
    c = baseline(size)
    c.name = "cma_scheduled_sampling_phinav"
    c.phinav.enabled = True
    return c
