"""Small synthetic LeRobot datasets and tiny backbones shared by the model / trainer tests
(imported by the other test_model*, test_train*, test_rscl* files; holds one sanity test)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from rsclviz.datasets import Episode, write_dataset

CAMERAS = ("front", "wrist")
TASKS = ("reach the target", "open the door")


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models on a shared 2-core machine: one torch thread is 2-8x faster than two (OpenMP
    threads wait on each other whenever another process holds a core)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_episode(i: int, length: int = 40, size: int = 32, seed: int = 0) -> Episode:
    """A smooth 10-d state trajectory, actions = scaled state velocity (+ a gripper bit), and two
    camera views with a coloured square whose position follows the state."""
    rng = np.random.default_rng([seed, i])
    t = np.linspace(0, 1, length, dtype=np.float32)[:, None]
    a0, a1 = rng.uniform(-1, 1, (2, 10)).astype(np.float32)
    state = (a0 + (a1 - a0) * np.sin(np.pi * t / 2) + 0.1 * np.sin(6 * t + i)).astype(np.float32)
    vel = np.diff(state, axis=0, append=state[-1:] + (state[-1:] - state[-2:-1]))
    action = np.concatenate([vel[:, :6] * 10, (t > 0.5).astype(np.float32)], axis=1).astype(np.float32)
    images = {}
    for k, cam in enumerate(CAMERAS):
        img = np.zeros((length, size, size, 3), np.uint8)
        img[..., k] = 40 + 30 * (i % 3)
        for f in range(length):
            x = int((state[f, 2 * k] + 1.5) / 3 * (size - 8)) % (size - 8)
            y = int((state[f, 2 * k + 1] + 1.5) / 3 * (size - 8)) % (size - 8)
            img[f, y:y + 8, x:x + 8] = (200, 80 + 40 * k, 60)
        images[cam] = img
    return Episode(index=i, task=TASKS[i % len(TASKS)],
                   features={"observation.state": state, "action": action},
                   images=images, meta={"family": i % 2, "family_name": f"fam{i % 2}"})


def make_dataset(root: Path, episodes: int = 2, length: int = 40, size: int = 32, seed: int = 0) -> Path:
    write_dataset(root, [make_episode(i, length, size, seed) for i in range(episodes)], fps=10,
                  progress=False)
    return root


def make_backbone(root: Path, data: Path, steps: int = 3) -> Path:
    from rsclviz.train.pretrain import pretrain_backbone
    pretrain_backbone(data, root, size="tiny", steps=steps, batch_size=16, progress=False)
    return root


def test_synthetic_dataset_reads_back(tmp_path):
    from rsclviz.datasets.reader import open_dataset
    ds = open_dataset(make_dataset(tmp_path / "d"))
    assert ds.cameras == list(CAMERAS) and ds.num_episodes == 2
    ep = ds.load_episode(1)
    assert ep.features["action"].shape == (40, 7) and ep.images["wrist"].shape == (40, 32, 32, 3)
    assert ds.stats["observation.state"]["min"] is not None
