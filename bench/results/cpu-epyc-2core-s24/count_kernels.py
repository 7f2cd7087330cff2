"""How many kernels the compiled tiny transformer (fwd + bwd) runs against the launching aten ops of eager."""
import collections, sys
import torch
from torch.utils._python_dispatch import TorchDispatchMode
sys.path.insert(0, "/work/main/tests")
import miretr_fast
from miretr_fast.model import get_config
from miretr_fast.model.transformer import InstanceAwareGeometricTransformer
from test_compile import _transformer_inputs, _run_and_grads
from torch._inductor import metrics

VIEWS = {"view", "t", "transpose", "detach", "expand", "slice", "select", "unsqueeze", "squeeze", "_unsafe_view",
         "alias", "as_strided", "permute", "reshape", "split", "unbind", "split_with_sizes", "_reshape_alias", "lift_fresh"}
class Count(TorchDispatchMode):
    def __init__(self): super().__init__(); self.c = collections.Counter()
    @classmethod
    def ignore_compile_internals(cls): return True
    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.c[func.overloadpacket.__name__] += 1
        return func(*args, **(kwargs or {}))

cfg = get_config("bin").transformer
torch.manual_seed(0)
net = InstanceAwareGeometricTransformer(cfg).eval()
inputs = _transformer_inputs(60, 30, cfg, seed=1)
with miretr_fast.use_backend("warp"):
    with Count() as c:
        _run_and_grads(net, inputs)
    total = sum(c.c.values()); launching = sum(v for k, v in c.c.items() if k not in VIEWS)
    print(f"eager: {total} aten ops, {launching} not views/aliases")
    net.compile_forward()
    metrics.reset()
    _run_and_grads(net, inputs)
    print("inductor generated kernels (fwd+bwd, one compile):", metrics.generated_kernel_count)
    with Count() as c2:
        _run_and_grads(net, inputs)
    total = sum(c2.c.values()); launching = sum(v for k, v in c2.c.items() if k not in VIEWS)
    print(f"compiled: {total} aten ops dispatched outside inductor's kernels, {launching} not views/aliases; top:",
          c2.c.most_common(12))
