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

__all__ = [
    "ForwardResult",
    "HSMMParams",
    "Posterior",
    "ViterbiResult",
    "duration_logpmf",
    "forward",
    "posterior",
    "viterbi",
]
