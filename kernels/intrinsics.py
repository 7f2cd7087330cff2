"""Fast-math intrinsics: one PTX instruction on CUDA where the correctly rounded libm call costs several, the
exact libm function on CPU (so CPU results stay bit-identical to wp.length) and for float64. (The Sinkhorn
kernels' ``ex2`` lives in :mod:`kernels.sinkhorn`, as measured on CUDA in run 8.)"""
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func_native("""
#if defined(__CUDA_ARCH__)
float y;
asm("sqrt.approx.ftz.f32 %0, %1;" : "=f"(y) : "f"(x));
return y;
#else
return sqrtf(x);
#endif
""")
def sqrt_approx_f32(x: wp.float32) -> wp.float32: ...


@wp.func
def fast_length(v: wp.vec3f):
    """|v| with one MUFU sqrt on CUDA (relative error ~2^-23, instead of the ~10 instructions of the
    correctly rounded one); exactly wp.length on CPU."""
    return sqrt_approx_f32(wp.dot(v, v))


@wp.func
def fast_length(v: wp.vec3d):  # noqa: F811 (overload): float64 keeps the exact sqrt
    return wp.length(v)
