"""Experiment entry points (absl scripts); run as `python -m experiments.<name>`."""
