"""All dataset constants in one place (metres)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DataConfig:
    """Scene generation, preprocessing and evaluation constants.

    The voxel size is 2 mm: the parts are 3-10 cm across (ROBI-sized; the authors use 1.5 mm on ROBI), and a
    bin scene of the default size then has roughly 10-30k points. Derived radii follow the authors' rules
    (notes sections 2, 6, 7) in units of the voxel ``v``: conv radius 2.5 v, superpoints at stage 3
    (8 v = 16 mm), GT matching radius 2 v, RTE threshold 4 v, IR radius 2.5 v (5 mm, ROBI's value).
    """

    voxel_size: float = 0.002
    diameter_range: tuple[float, float] = (0.03, 0.10)
    sample_spacing_factor: float = 1.0 / 3.0  # dense surface samples are voxel_size / 3 apart before voxelizing

    # complete protocol ("4-16 random poses of a model")
    complete_instances: tuple[int, int] = (4, 16)
    complete_noise: float = 0.0  # std of Gaussian point noise (m); 0 = noise-free
    complete_gap: float = 0.002  # minimum gap between bounding spheres of two copies

    # bin protocol (a tote seen by a depth camera above it)
    bin_instances: tuple[int, int] = (5, 30)
    bin_interior: tuple[float, float] = (0.24, 0.18)  # inner x, y extent
    bin_wall_height: float = 0.08
    bin_wall_thickness: float = 0.01
    stack_cell: float = 0.002  # height-field cell of the stacking (m)
    stack_gap: float = 0.0005  # clearance added when a part is dropped onto the pile
    drop_candidates: int = 16  # random xy drops tried per copy; it rests at the lowest (parts fill the gaps)
    max_pile_height: float = 0.3  # a copy that would end higher is left out (the bin is full)
    flat_probability: float = 0.75  # fraction of copies resting on their flattest side (rest: any orientation)
    camera_height: float = 0.6  # above the floor
    camera_jitter: float = 0.01  # random xy offset of the camera
    camera_clearance: float = 0.1  # the camera rises to stay this far above the highest copy
    image_size: tuple[int, int] = (320, 240)  # width, height (pixels); ~0.8 mm per pixel at the floor
    depth_noise: float = 0.0003  # std of depth noise along each ray (m)

    # preprocessing pyramid and ground truth
    num_stages: int = 4
    radius_factor: float = 2.5
    neighbor_limits: tuple[int, ...] = (40, 40, 40, 40)
    superpoint_knn: int = 32  # kNN graph of scene superpoints (ROBI: 32)
    patch_size: int = 64  # points per superpoint patch (point_to_node_max_point)
    num_gt_node_corr: int = 128

    @property
    def matching_radius(self) -> float:
        return 2.0 * self.voxel_size

    @property
    def superpoint_voxel(self) -> float:
        return self.voxel_size * 2 ** (self.num_stages - 1)

    @property
    def rte_threshold(self) -> float:
        return 4.0 * self.voxel_size

    @property
    def ir_radius(self) -> float:
        return 2.5 * self.voxel_size
