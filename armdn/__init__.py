"""armdn: the auto-conditioned recurrent mixture density network (Zhang et al. 2019).

Modules: `mdn` (mixture head), `model` (LSTM stack + head), `unroll` (auto-conditioned
training unroll, generation), `train` (loss, optax, `make_train`), `checkpoint` (save / restore
a TrainState), `smoothing` (trajectory optimiser; its function is `armdn.smooth`), `synthetic`
(test data). These import no simulator. The scene layer imports envs and is imported on its own: `armdn.policy` (the adapter for `envs.rollout`:
`from armdn.policy import make_policy`), `armdn.scenes` (the paper's variants, datasets,
training of seeds) and `armdn.evaluation` (closed-loop evaluation, task stages).
"""

from armdn import checkpoint, mdn, model, synthetic, train, unroll  # noqa: F401
from armdn.mdn import Mixture, log_prob, mean, mode, sample  # noqa: F401
from armdn.model import ModelConfig, Normalizer, Params  # noqa: F401
from armdn.smoothing import smooth  # noqa: F401
from armdn.train import TrainConfig, make_train  # noqa: F401
from armdn.unroll import UnrollConfig, generate, schedule_mask, train_unroll  # noqa: F401
