"""The scene record shared by both protocols, and its .npz format."""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np


@dataclass
class Scene:
    """One multi-instance registration pair (metres, model -> scene poses).

    Attributes:
        points: (N, 3) float32 scene cloud (voxelized at the config voxel size).
        labels: (N,) int64 instance index per scene point, -1 = background (floor, bin walls).
        model_points: (M, 3) float32 model cloud (voxelized, model frame).
        poses: (K, 4, 4) float64, pose k maps model points onto instance k of the scene.
        visibility: (K,) float32, fraction of model points with a scene point of that instance within one voxel.
        symmetric: rotational symmetry flag of the part; diameter: the part's diameter (m).
        family: part family; protocol: "complete" or "bin"; split; seed.
        mesh_vertices / mesh_faces: (V, 3) float64 / (F, 3) int64 model mesh (for checks and pictures).
        camera: (4, 4) float64 camera-to-scene pose for bins (identity for complete scenes).
    """

    points: np.ndarray
    labels: np.ndarray
    model_points: np.ndarray
    poses: np.ndarray
    visibility: np.ndarray
    symmetric: bool
    diameter: float
    family: str
    protocol: str
    split: str
    seed: int
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    camera: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def num_instances(self) -> int:
        return int(self.poses.shape[0])

    def save(self, path) -> None:
        """Write a compressed .npz (strings and flags as 0-d arrays)."""
        np.savez_compressed(Path(path), **{f.name: np.asarray(getattr(self, f.name)) for f in fields(self)})

    @classmethod
    def load(cls, path) -> "Scene":
        with np.load(Path(path), allow_pickle=False) as z:
            missing = [f.name for f in fields(cls) if f.name not in z.files]
            if missing:
                raise ValueError(f"{path}: not a scene file (missing {missing})")
            kw = {f.name: z[f.name] for f in fields(cls)}
        for name, cast in (("symmetric", bool), ("diameter", float), ("family", str), ("protocol", str),
                           ("split", str), ("seed", int)):
            kw[name] = cast(kw[name][()])
        return cls(**kw)
