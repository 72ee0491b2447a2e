"""Trajectory-instruction alignment (paper Sec. 3.4): the TIAW weight lambda of a hindsight pair."""

from phinav_jax.scoring.tiaw import LAMBDA_MODES, cosine_matrix, tiaw, tiaw_lambda

__all__ = ["LAMBDA_MODES", "cosine_matrix", "tiaw", "tiaw_lambda"]
