"""cpu_dense_compact before (46d67ef) and after the branch-free sweep, side by side on the same cell arrays
(the dense key space of the 100k-point benchmark scene), alternating, medians of 60 calls each."""
import importlib.util, time, torch, warp as wp
import miretr_fast.kernels.grid_subsample as new_k
from miretr_fast.bindings import grid_subsample as bg, runtime
from miretr_fast import ops
from bench.bench_grid_subsample import scene
spec = importlib.util.spec_from_file_location("gs_old_kernels", "/tmp/gs_old_kernels.py")
old_k = importlib.util.module_from_spec(spec); spec.loader.exec_module(old_k)
pts, lengths = scene(100_000, "cpu")
ops.grid_subsample(pts, lengths, 0.02, backend="warp")  # init Warp + compile
# capture the accumulate inputs by running the binding's dense path once with a spy
captured = {}
real = runtime.launch
def spy(kernel, dim, args, device, **kw):
    if kernel is new_k.cpu_dense_compact:  # inputs as the accumulation left them (the sweep overwrites counts)
        captured["sum"], captured["count"] = args[0].tensor.clone(), args[1].clone()
        captured["base"] = args[2]
    return real(kernel, dim, args, device, **kw)
bg.runtime.launch = spy
bg._cpu_forward(pts, lengths, 0.02, False)
bg.runtime.launch = real
cell_sum_t, cell_count_t, base_t = captured["sum"], captured["count"], captured["base"]
b, total, n = lengths.numel(), cell_count_t.numel(), pts.shape[0]
vec = runtime.vec3_dtype(pts.dtype)
def fresh():
    return cell_count_t.clone()
out = torch.empty((n, 3)); counts = torch.empty(n + 1, dtype=torch.int32); ol = torch.empty(b, dtype=torch.int64)
nv = torch.empty(1, dtype=torch.int32); vc = torch.empty(n + 1, dtype=torch.int32)
# plain wp.launch for both (the binding's launch replay keys recorded launches by kernel name)
W = lambda t, dt=None: wp.from_torch(t, dtype=dt) if dt is not None else wp.from_torch(t)  # noqa: E731
ws, wb, wout = W(cell_sum_t, wp.vec3d), W(base_t), W(out, wp.vec3f)
wcounts, wol, wnv, wvc = W(counts), W(ol), W(nv), W(vc)
def run_old(cc):
    wp.launch(old_k.cpu_dense_compact, 1, [ws, W(cc), wb, b, total, wout, wcounts, wol, wnv], device="cpu")
def run_new(cc):
    wp.launch(new_k.cpu_dense_compact, 1, [ws, W(cc), wb, b, total, wvc, wout, wcounts, wol, wnv], device="cpu")
print("warm old", flush=True); run_old(fresh()); print("warm new", flush=True); run_new(fresh()); print("ok", flush=True)
t_old, t_new = [], []
for _ in range(60):
    for fn, acc_t in ((run_old, t_old), (run_new, t_new)):
        cc = fresh(); t0 = time.perf_counter(); fn(cc); acc_t.append(time.perf_counter() - t0)
med = lambda v: sorted(v)[len(v) // 2] * 1e3
print(f"cpu_dense_compact, {total} cells, {int(nv[0])} voxels: before {med(t_old):.3f} ms, after {med(t_new):.3f} ms")
