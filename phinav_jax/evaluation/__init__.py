"""Evaluation: VLN-CE navigation metrics (JAX) and their plain-numpy reference."""
