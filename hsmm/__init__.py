"""Task-parameterised hidden semi-Markov models: inference kernels, models, learning, sequencing."""

from hsmm.inference import (
    ForwardResult,
    HSMMParams,
    Posterior,
    ViterbiResult,
    duration_logpmf,
    forward,
    posterior,
    viterbi,
)
from hsmm import gaussian, learn, lqt, sequence, tpgmm
from hsmm.gaussian import Frames
from hsmm.learn import Skill
from hsmm.sequence import cascade, independent, plan, reproduce

__all__ = [
    "ForwardResult",
    "HSMMParams",
    "Posterior",
    "ViterbiResult",
    "duration_logpmf",
    "forward",
    "posterior",
    "viterbi",
    "Frames",
    "Skill",
    "cascade",
    "plan",
    "reproduce",
    "independent",
    "gaussian",
    "learn",
    "lqt",
    "sequence",
    "tpgmm",
]
