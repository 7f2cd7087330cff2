import sys
import torch
from torch._dynamo.utils import counters
sys.path.insert(0, "/work/main/tests")
import miretr_fast
from miretr_fast.model import get_config
from miretr_fast.model.transformer import InstanceAwareGeometricTransformer
from test_compile import _transformer_inputs
from torch._inductor import metrics

cfg = get_config("bin").transformer
torch.manual_seed(0)
net = InstanceAwareGeometricTransformer(cfg).eval()
inputs = _transformer_inputs(60, 30, cfg, seed=1)
with miretr_fast.use_backend("warp"):
    net.compile_forward()
    metrics.reset()
    ins = [t.clone().requires_grad_() if isinstance(t, torch.Tensor) and t.is_floating_point() else t for t in inputs]
    out = net(*ins)
    print("after forward compile: kernels", metrics.generated_kernel_count, dict(counters["stats"]))
    loss = out["ref_feats"].square().sum() + out["src_feats"].sin().sum() + sum(x.sum() for x in out["mask_logits"])
    loss.backward()
    print("after backward compile: kernels", metrics.generated_kernel_count, dict(counters["stats"]))
