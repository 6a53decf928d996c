"""Task-parameterised hidden semi-Markov models: inference kernels, models, learning, sequencing.

The names below load their submodule on first use (PEP 562 `__getattr__`), so that `import hsmm`
loads neither the models nor optax, nor (through the scene pipelines) `envs`. `hsmm.forward`,
`from hsmm import plan`, `hsmm.learn` and the like work as plain attributes.

Scene pipelines (they import `envs`): `hsmm.scenes` (skills learned from the scenes'
demonstrations, skill files) and `hsmm.scene_planner` (plans, execution and evaluation in
episodes), `hsmm.scene_replan` (replanning when the target moves mid-episode).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# public name -> the submodule that defines it
_ATTRIBUTES = {
    "ForwardResult": "hsmm.kernels",
    "HSMMParams": "hsmm.kernels",
    "Posterior": "hsmm.kernels",
    "ViterbiResult": "hsmm.kernels",
    "duration_logpmf": "hsmm.inference",
    "forward": "hsmm.inference",
    "posterior": "hsmm.inference",
    "viterbi": "hsmm.inference",
    "Frames": "hsmm.gaussian",
    "Skill": "hsmm.learn",
    "cascade": "hsmm.sequence",
    "independent": "hsmm.sequence",
    "plan": "hsmm.sequence",
    "reproduce": "hsmm.sequence",
}
_SUBMODULES = ("gaussian", "inference", "kernels", "learn", "lqt", "scene_planner", "scene_replan", "scenes", "sequence", "tpgmm")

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

if TYPE_CHECKING:
    from hsmm import gaussian, learn, lqt, sequence, tpgmm
    from hsmm.gaussian import Frames
    from hsmm.inference import duration_logpmf, forward, posterior, viterbi
    from hsmm.kernels import ForwardResult, HSMMParams, Posterior, ViterbiResult
    from hsmm.learn import Skill
    from hsmm.sequence import cascade, independent, plan, reproduce


def __getattr__(name: str) -> object:
    if name in _ATTRIBUTES:
        value = getattr(importlib.import_module(_ATTRIBUTES[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"hsmm.{name}")
    else:
        raise AttributeError(f"module 'hsmm' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_ATTRIBUTES) | set(_SUBMODULES))
