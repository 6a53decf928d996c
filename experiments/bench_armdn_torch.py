"""PyTorch peer of the armdn train step, for `experiments/bench_armdn.py` (torch is optional).

The same model and schedule as `armdn`: L LSTM layers, the input s_t fed to every layer
(layer l > 0 gets [s_t, h^{l-1}_t]), a linear MDN head on [h^1_t, .., h^L_t] with m isotropic
Gaussians (sigma = min_scale + softplus(raw)), the masked NLL, Adam after global-norm
clipping. Teacher forcing runs each layer as one cuDNN `nn.LSTM` call over the whole sequence;
auto-conditioning (u ground-truth steps, then v steps fed the detached mixture mean) forces a
step-by-step loop of `nn.LSTMCell`s in Python.

The project does not depend on torch: it is imported inside the functions here, and
`available()` says why it cannot run where it is absent.
"""

from __future__ import annotations

import math
import statistics
import time
from typing import Any


def available() -> tuple[bool, str]:
    """(True, version) when torch imports, else (False, the reason)."""
    try:
        import torch
    except Exception as e:  # ImportError, or a broken install
        return False, f"torch not importable here ({type(e).__name__}: {e})"
    return True, torch.__version__


def _build(sizes: dict[str, int], cell: bool, device):
    import torch
    from torch import nn

    S, H, L, M, D = sizes["S"], sizes["H"], sizes["L"], sizes["M"], sizes["D"]

    class Peer(nn.Module):
        def __init__(self):
            super().__init__()
            mk = (lambda i: nn.LSTMCell(i, H)) if cell else (lambda i: nn.LSTM(i, H))
            self.layers = nn.ModuleList([mk(S + (H if l > 0 else 0)) for l in range(L)])
            for layer in self.layers:  # forget bias 1, as armdn.model.init
                for name, p in layer.named_parameters():
                    if name.startswith("bias_ih"):
                        with torch.no_grad():
                            p[H:2 * H].add_(1.0)
            self.head = nn.Linear(L * H, M + M * D + M)

        def mixture(self, feats):
            raw = self.head(feats)
            logits = raw[..., :M]
            means = raw[..., M:M + M * D].unflatten(-1, (M, D))
            log_scales = torch.log(1e-3 + nn.functional.softplus(raw[..., M + M * D:]))
            return logits, means, log_scales

        def mean(self, feats):
            logits, means, _ = self.mixture(feats)
            return (torch.softmax(logits, -1)[..., None] * means).sum(-2)

        def features_tf(self, x):  # x [T, B, S]
            hs, below = [], None
            for l, lstm in enumerate(self.layers):
                out, _ = lstm(x if l == 0 else torch.cat([x, below], -1))
                hs.append(out)
                below = out
            return torch.cat(hs, -1)

        def features_ac(self, x, gt):  # x [T, B, S], gt: list of bool
            T, B = x.shape[:2]
            h = [x.new_zeros(B, H) for _ in range(L)]
            c = [x.new_zeros(B, H) for _ in range(L)]
            feats, pred = [], None
            for t in range(T):
                xt = x[t] if gt[t] else torch.cat([pred, x[t, :, D:]], -1)
                below = None
                for l, lstm in enumerate(self.layers):
                    h[l], c[l] = lstm(xt if l == 0 else torch.cat([xt, below], -1), (h[l], c[l]))
                    below = h[l]
                f = torch.cat(h, -1)
                feats.append(f)
                if t + 1 < T and not gt[t + 1]:
                    pred = self.mean(f).detach()
            return torch.stack(feats)

    return Peer().to(device)


def _nll(model, feats, target, mask):
    import torch

    logits, means, log_scales = model.mixture(feats)
    D = means.shape[-1]
    z = (target[..., None, :] - means) * torch.exp(-log_scales)[..., None]
    comp = -0.5 * (z * z).sum(-1) - D * log_scales - 0.5 * D * math.log(2 * math.pi)
    lp = torch.logsumexp(torch.log_softmax(logits, -1) + comp, -1)
    return -(lp * mask).sum() / mask.sum().clamp_min(1.0)


def time_train_step(sizes: dict[str, int], *, auto_conditioning: bool, u: int = 5, v: int = 5, n_runs: int = 10,
                    n_warmup: int = 3, device: str | None = None, allow_tf32: bool = True, seed: int = 0) -> dict[str, Any]:
    """Time one Adam train step (forward, backward, clip, update) of the peer; a record in the
    format of `experiments.bench_harness.time_fn` (compile_s None; the first call is a warm-up)."""
    import torch

    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.backends.cuda.matmul.allow_tf32 = allow_tf32
    torch.backends.cudnn.allow_tf32 = allow_tf32
    torch.manual_seed(seed)
    B, T, S = sizes["B"], sizes["T"], sizes["S"]
    model = _build(sizes, cell=auto_conditioning, device=dev)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.randn(T, B, S, device=dev)
    mask = torch.ones(T - 1, B, device=dev)
    gt = [(t % (u + v)) < u for t in range(T)] if auto_conditioning else [True] * T

    def step():
        opt.zero_grad(set_to_none=True)
        feats = model.features_ac(x, gt) if auto_conditioning else model.features_tf(x)
        loss = _nll(model, feats[:-1], x[1:, :, :sizes["D"]], mask)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        return loss

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    t0 = time.perf_counter()
    step()
    sync()
    first = time.perf_counter() - t0
    for _ in range(n_warmup):
        step()
    sync()
    times = []
    for _ in range(n_runs):
        t0 = time.perf_counter()
        loss = step()
        sync()
        times.append(time.perf_counter() - t0)
    q = statistics.quantiles(times, n=4) if len(times) >= 2 else [times[0]] * 3
    name = (f"torch LSTMCell loop, auto-conditioning u={u} v={v}" if auto_conditioning
            else "torch cuDNN nn.LSTM, teacher forcing" if dev.type == "cuda" else "torch nn.LSTM, teacher forcing")
    return {
        "name": name,
        "device": {"backend": "torch-" + dev.type,
                   "device_kind": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
                   "torch": torch.__version__, "cudnn": torch.backends.cudnn.version() if dev.type == "cuda" else None,
                   "allow_tf32": allow_tf32},
        "compile_s": None, "first_call_s": first,
        "median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "iqr_s": q[2] - q[0],
        "n_runs": n_runs, "n_warmup": n_warmup, "sizes": dict(sizes), "final_loss": float(loss.detach()),
    }
