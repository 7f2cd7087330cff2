"""Torch-facing wrapper of :mod:`miretr_fast.kernels.raycast`: a triangle mesh on a device, ray casting and
closest-point queries. Not differentiable (the scene generator and the tests use it on numpy data)."""
from __future__ import annotations

import numpy as np
import torch
import warp as wp

from miretr_fast.kernels import raycast as k
from . import runtime


class RayMesh:
    """A Warp BVH over a triangle mesh.

    Args:
        vertices: (V, 3) float array (numpy or torch; converted to float32).
        faces: (F, 3) integer array of vertex indices.
        device: torch device (``"cpu"`` or ``"cuda"``).
        winding_number: build the winding-number data needed by :meth:`closest` (costs build time).
    """

    def __init__(self, vertices, faces, device="cpu", winding_number: bool = False):
        self.device = torch.device(device)
        runtime.check_device(self.device)
        v = torch.as_tensor(np.asarray(vertices, dtype=np.float32)).to(self.device).contiguous()
        f = torch.as_tensor(np.asarray(faces, dtype=np.int32).reshape(-1)).to(self.device).contiguous()
        if v.ndim != 2 or v.shape[1] != 3 or f.numel() % 3 or f.numel() == 0:
            raise ValueError("RayMesh: vertices must be (V, 3) and faces (F, 3) with F >= 1")
        if int(f.min()) < 0 or int(f.max()) >= v.shape[0]:
            raise ValueError("RayMesh: faces index out of range of vertices")
        self._v, self._f = v, f  # keep the memory alive: the mesh views it
        with runtime.torch_stream(self.device):
            self.mesh = wp.Mesh(points=runtime.wp_array(v, wp.vec3f), indices=runtime.wp_array(f),
                                support_winding_number=winding_number)

    def cast(self, origin, directions, max_t: float = 1.0e6) -> torch.Tensor:
        """Closest hit face per ray from ``origin`` (3,) along ``directions`` (R, 3); (R,) int64, -1 = miss."""
        d = torch.as_tensor(np.asarray(directions, dtype=np.float32)).to(self.device).contiguous()
        face = torch.empty(d.shape[0], dtype=torch.int32, device=self.device)
        o = wp.vec3f(*[float(x) for x in np.asarray(origin, dtype=np.float32)])
        runtime.launch(k.cast_rays, d.shape[0], [self.mesh.id, o, runtime.typed(d, wp.vec3f), float(max_t),
                                                 face], self.device)
        return face.to(torch.int64)

    def closest(self, points, max_dist: float = 1.0e3) -> tuple[torch.Tensor, torch.Tensor]:
        """Distance to the surface (R,) float32 and inside flags (R,) bool of ``points`` (R, 3)."""
        p = torch.as_tensor(np.asarray(points, dtype=np.float32)).to(self.device).contiguous()
        dist = torch.empty(p.shape[0], dtype=torch.float32, device=self.device)
        inside = torch.empty(p.shape[0], dtype=torch.int32, device=self.device)
        runtime.launch(k.closest_points, p.shape[0], [self.mesh.id, runtime.typed(p, wp.vec3f), float(max_dist),
                                                       dist, inside], self.device)
        return dist, inside.bool()
