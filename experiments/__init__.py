"""Experiments: sweeps of independent episode jobs (`experiments.sweep`), their profiles
(`experiments.profiles`) and the scripts that tabulate results (run them from the
repository root: `.venv/bin/python experiments/<script>.py`)."""
