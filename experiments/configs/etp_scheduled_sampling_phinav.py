"""The panoramic topological agent with scheduled sampling + Phi-Nav: on every batch the hindsight
speaker describes each executed path (its video: the 4-view panorama at every decision, the
paper's ETPNav parsing, Appendix A), TIAW scores it on those panoramas, and the update trains on
L = L_expert + lambda L_hindsight (Eq. 7) over the decisions.

  python -m experiments.train --config=experiments/configs/etp_scheduled_sampling_phinav.py \
      --workdir=runs/etp_ss_phinav
"""

from experiments.configs.etp_scheduled_sampling import get_config as baseline


def get_config(size: str = "small"):
    c = baseline(size)
    c.name = "etp_scheduled_sampling_phinav"
    c.phinav.enabled = True
    return c
