"""The command line: subcommands listed, flags map onto frozen configs."""

import dataclasses
import subprocess
import sys

import pytest

from experiments.__main__ import SUBCOMMANDS, build_parser
from experiments.cli import config_from_args


def test_help_lists_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "experiments", "--help"], capture_output=True, text=True, check=True)
    for name in SUBCOMMANDS:
        assert name in out.stdout


def test_flags_map_onto_a_frozen_config():
    args = build_parser().parse_args(["quickstart", "--out", "/tmp/x", "--seed", "3"])
    config = config_from_args(args._module.Config, args)
    assert config.out == "/tmp/x" and config.seed == 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.seed = 4  # type: ignore[misc]
    hash(config)


def test_bad_flag_value_is_a_usage_error():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["quickstart", "--seed", "three"])


@pytest.mark.parametrize("field,value", [("hsmm_demos", 0), ("hsmm_demos", 501), ("hsmm_eval", 0), ("n_eval", 0)])
def test_quickstart_rejects_impossible_sizes(field, value):
    from experiments import quickstart

    with pytest.raises(ValueError, match=field):
        quickstart.Config(**{field: value})
