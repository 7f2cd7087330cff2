"""Mesh queries for the scene generator: closest ray hits (depth-camera rendering) and closest points with
an inside/outside sign (collision and label checks).

The kernels return only face indices, distances and signs; the generator recomputes hit positions from the
face in float64 on the host, so rendered points do not depend on the device's float rounding.
"""
import warp as wp

wp.set_module_options({"enable_backward": False})  # gradients are the bindings' torch autograd Functions


@wp.kernel
def cast_rays(
    mesh: wp.uint64,
    origin: wp.vec3f,
    directions: wp.array(dtype=wp.vec3f),
    max_t: float,
    face: wp.array(dtype=wp.int32),
):
    """face[i] = index of the closest face hit by the ray origin + t * directions[i], 0 <= t <= max_t, or -1."""
    i = wp.tid()
    hit = wp.mesh_query_ray(mesh, origin, directions[i], max_t)
    if hit.result:
        face[i] = hit.face
    else:
        face[i] = -1


@wp.kernel
def closest_points(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3f),
    max_dist: float,
    dist: wp.array(dtype=wp.float32),
    inside: wp.array(dtype=wp.int32),
):
    """Unsigned distance to the surface (max_dist when farther) and 1 if the point is inside (winding number)."""
    i = wp.tid()
    p = points[i]
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist)
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        dist[i] = wp.length(p - c)
        if q.sign < 0.0:
            inside[i] = 1
        else:
            inside[i] = 0
    else:
        dist[i] = max_dist
        inside[i] = 0
