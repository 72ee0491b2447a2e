"""Experiment entry points (absl scripts); run as `python -m experiments.<name>`.

Importing the package first silences third-party noise (experiments/cli.py:
`silence_third_party`), before any script imports jax or mujoco.
"""

from experiments.cli import silence_third_party

silence_third_party()
