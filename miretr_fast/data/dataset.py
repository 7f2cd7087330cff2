"""Torch datasets of scenes: generated on the fly by seed, or read from a directory of .npz files."""
from __future__ import annotations

from pathlib import Path

import torch
from torch.utils.data import Dataset

from .config import DataConfig
from .scene import Scene
from .scene_bin import make_bin_scene
from .scene_complete import make_complete_scene


def make_scene(protocol: str, split: str, seed: int, config: DataConfig = DataConfig(), device: str = "cpu",
               **overrides) -> Scene:
    """One scene of ``protocol`` ("complete" or "bin"); ``device`` is where bins are ray-cast."""
    if protocol == "complete":
        return make_complete_scene(split, seed, config, **overrides)
    if protocol == "bin":
        return make_bin_scene(split, seed, config, device=device, **overrides)
    raise ValueError(f"protocol must be 'complete' or 'bin', got {protocol!r}")


def scene_to_item(scene: Scene) -> dict:
    """Torch view of a scene: ``points`` (N, 3) float32, ``labels`` (N,) int64, ``model_points`` (M, 3)
    float32, ``poses`` (K, 4, 4) float32, ``visibility`` (K,), ``symmetric`` bool, ``diameter`` float, plus
    ``family``, ``protocol``, ``seed``."""
    return {
        "points": torch.from_numpy(scene.points).float(),
        "labels": torch.from_numpy(scene.labels).long(),
        "model_points": torch.from_numpy(scene.model_points).float(),
        "poses": torch.from_numpy(scene.poses).float(),
        "visibility": torch.from_numpy(scene.visibility).float(),
        "symmetric": bool(scene.symmetric),
        "diameter": float(scene.diameter),
        "family": scene.family,
        "protocol": scene.protocol,
        "seed": int(scene.seed),
    }


class SyntheticSceneDataset(Dataset):
    """``num_scenes`` scenes of a protocol and split; item i is the scene of seed ``base_seed + i``.

    With ``cache_dir``, a scene is written there as ``{protocol}_{split}_{seed:06d}.npz`` the first time and
    read back afterwards."""

    def __init__(self, protocol: str, split: str, num_scenes: int, base_seed: int = 0,
                 config: DataConfig = DataConfig(), device: str = "cpu", cache_dir=None):
        if protocol not in ("complete", "bin"):
            raise ValueError(f"protocol must be 'complete' or 'bin', got {protocol!r}")
        if split not in ("train", "val", "test"):
            raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
        if int(num_scenes) < 0:
            raise ValueError(f"num_scenes must be >= 0, got {num_scenes}")
        self.protocol, self.split, self.n = protocol, split, int(num_scenes)
        self.base_seed, self.config, self.device = int(base_seed), config, device
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None

    def __len__(self) -> int:
        return self.n

    def scene(self, index: int) -> Scene:
        if not 0 <= index < self.n:
            raise IndexError(f"index {index} out of range for {self.n} scenes")
        seed = self.base_seed + index
        if self.cache_dir is not None:
            path = self.cache_dir / f"{self.protocol}_{self.split}_{seed:06d}.npz"
            if path.exists():
                return Scene.load(path)
            scene = make_scene(self.protocol, self.split, seed, self.config, self.device)
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            scene.save(path)
            return scene
        return make_scene(self.protocol, self.split, seed, self.config, self.device)

    def __getitem__(self, index: int) -> dict:
        return scene_to_item(self.scene(index))


class NpzSceneDataset(Dataset):
    """Scenes read from the .npz files of a directory (as written by ``miretr-fast make-data``), sorted by name."""

    def __init__(self, directory):
        self.files = sorted(Path(directory).glob("*.npz"))
        if not self.files:
            raise FileNotFoundError(f"no .npz scenes in {directory}")

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> dict:
        return scene_to_item(Scene.load(self.files[index]))
