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
with miretr_fast.use_backend("warp"), torch.no_grad():
    net.compile_forward()
    metrics.reset()
    net(*inputs)
    print("inference-only forward: kernels", metrics.generated_kernel_count, dict(counters["stats"]))
