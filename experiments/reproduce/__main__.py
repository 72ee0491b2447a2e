"""`python -m experiments.reproduce`: see the package's docstring."""

from absl import app

from experiments.reproduce.cli import define_flags, main

define_flags()
app.run(main)

