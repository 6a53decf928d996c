"""Experiments: the papers' experiments in simulation, sweeps, benchmarks and the CLI.

Run `python -m experiments --help` for the subcommands.
"""
