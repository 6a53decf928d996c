"""The `hsmm` package: public names load their submodule lazily."""

import subprocess
import sys
from pathlib import Path

import pytest

import hsmm
from hsmm import gaussian, inference, learn, lqt, sequence, tpgmm

ROOT = Path(__file__).resolve().parents[2]


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip()


def test_public_names_load_their_submodule_on_first_use():
    code = ("import sys, hsmm; before = 'hsmm.sequence' in sys.modules; p = hsmm.plan; "
            "print(before, 'hsmm.sequence' in sys.modules, p.__module__)")
    assert _run(code) == "False True hsmm.sequence"


def test_every_public_name_is_the_submodule_attribute():
    for name in hsmm.__all__:
        assert getattr(hsmm, name) is not None
    assert (hsmm.forward, hsmm.viterbi, hsmm.posterior, hsmm.HSMMParams) == (
        inference.forward, inference.viterbi, inference.posterior, inference.HSMMParams)
    assert (hsmm.cascade, hsmm.plan, hsmm.reproduce, hsmm.independent) == (
        sequence.cascade, sequence.plan, sequence.reproduce, sequence.independent)
    assert (hsmm.Skill, hsmm.Frames) == (learn.Skill, gaussian.Frames)
    assert (hsmm.learn, hsmm.lqt, hsmm.tpgmm, hsmm.gaussian) == (learn, lqt, tpgmm, gaussian)
    assert set(hsmm.__all__) <= set(dir(hsmm))
    with pytest.raises(AttributeError, match="no_such_name"):
        hsmm.no_such_name  # noqa: B018
