"""`python -m experiments.benchmark`: see the package's docstring for the stages and flags."""

from absl import app

from experiments.benchmark.runner import define_flags, main

define_flags()
app.run(main)
