"""Trajectory-instruction alignment (paper Sec. 3.4): the TIAW weight lambda of a hindsight pair."""

from phinav_jax.scoring.tiaw import LAMBDA_MODES, TIAWScores, batched_tiaw, cosine_matrix, tiaw

__all__ = ["LAMBDA_MODES", "TIAWScores", "batched_tiaw", "cosine_matrix", "tiaw"]
