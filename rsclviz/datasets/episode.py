"""The in-memory episode: what the generator produces, what the writer stores and what the
readers return. It is the contract between `rsclviz.sim`, the LeRobot writer and the readers.

Shapes (T = frames in the episode):
- `features[key]`: numeric arrays [T, ...]; rsclviz's own datasets use
  `observation.state` float32 [T, 10] (ee pos 3, ee 6D rotation 6, gripper opening 1),
  `observation.joints` float32 [T, J], `action` float32 [T, 7] (ee delta pos 3, delta
  axis-angle 3, gripper command 1) and `action.joints` float32 [T, J_act].
- `images[camera]`: uint8 [T, H, W, 3], one entry per camera, stored under the LeRobot key
  `observation.images.<camera>`.
- `task`: the natural-language instruction of the episode.
- `meta`: JSON-serialisable per-episode metadata (rsclviz datasets: task name, scene family
  and variant, success flag, seeds, ...); stored in `meta/rsclviz.json`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

IMAGE_PREFIX = "observation.images."


@dataclass
class Episode:
    index: int
    task: str
    features: dict[str, np.ndarray]
    images: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        """Number of frames T."""
        for arr in self.features.values():
            return int(arr.shape[0])
        for arr in self.images.values():
            return int(arr.shape[0])
        return 0

    def check(self) -> None:
        """Raise ValueError if arrays disagree on T or images are not uint8 [T, H, W, 3]."""
        t = self.length
        for key, arr in self.features.items():
            if arr.shape[0] != t:
                raise ValueError(f"episode {self.index}: feature {key!r} has {arr.shape[0]} frames, expected {t}")
        for cam, arr in self.images.items():
            if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] != 3 or arr.shape[0] != t:
                raise ValueError(f"episode {self.index}: camera {cam!r} must be uint8 [T={t}, H, W, 3], "
                                 f"got {arr.dtype} {arr.shape}")
