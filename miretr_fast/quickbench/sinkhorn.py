"""log_sinkhorn: 100 iterations on B matrices of (S+1) x (S+1) (MIRETR's point matching is 128 x 257 x 257)."""
import torch

from miretr_fast import ops
from . import Case


def _make(b: int, s: int, backward: bool):
    def make(device: str, backend: str):
        g = torch.Generator().manual_seed(b + s)
        scores = (torch.randn(b, s, s, generator=g) * 0.5).to(device)
        alpha = torch.tensor(1.0, device=device)
        if backward:
            scores.requires_grad_()
            alpha.requires_grad_()

            def run():
                out = ops.log_sinkhorn(scores, alpha, 100, backend=backend)
                return torch.autograd.grad(out.exp().sum(), [scores, alpha])

            return run

        def run_fwd():
            with torch.no_grad():
                return ops.log_sinkhorn(scores, alpha, 100, backend=backend)

        return run_fwd

    return make


CASES = [
    Case("log_sinkhorn", "fwd B=16 65x65", _make(16, 64, False)),
    Case("log_sinkhorn", "fwd+bwd B=16 65x65", _make(16, 64, True)),
    Case("log_sinkhorn", "fwd B=128 257x257", _make(128, 256, False), quick=False),
    Case("log_sinkhorn", "fwd+bwd B=128 257x257", _make(128, 256, True), quick=False),
]
