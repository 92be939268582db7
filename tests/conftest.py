"""Fixtures shared by the test modules: one torch thread, the small synthetic LeRobot dataset and
tiny backbone of the model / trainer tests, a bundle written through the CLI, a free port.

Builders are fixtures that return the builder (`make_dataset(root, episodes=4)`), so module-
scoped fixtures can use them too."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest
import torch

from rsclviz.cli import main
from rsclviz.datasets import Episode, write_dataset

CAMERAS = ("front", "wrist")
TASKS = ("reach the target", "open the door")


def pytest_collection_modifyitems(items):
    """The `slow` tests first (stable otherwise): with `-n 2 --dist worksteal` (.ci/run) one
    worker starts on them while the other takes the short ones and then steals what is left of
    its queue, so the two finish together instead of one starting the 3-minute pipeline test
    when the other has nothing left (longest first is the classic list-scheduling rule)."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models on a shared 2-core machine: one torch thread is 2-8x faster than two (OpenMP
    threads wait on each other whenever another process holds a core)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# -- the trainer's synthetic dataset and tiny backbone -------------------------------------------

def _episode(i: int, length: int = 40, size: int = 32, seed: int = 0) -> Episode:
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


def _dataset(root: Path, episodes: int = 2, length: int = 40, size: int = 32, seed: int = 0) -> Path:
    write_dataset(root, [_episode(i, length, size, seed) for i in range(episodes)], fps=10,
                  progress=False)
    return root


def _backbone(root: Path, data: Path, steps: int = 3) -> Path:
    from rsclviz.train.pretrain import pretrain_backbone
    pretrain_backbone(data, root, size="tiny", steps=steps, batch_size=16, progress=False)
    return root


@pytest.fixture(scope="session")
def make_episode():
    """make_episode(i, length=40, size=32, seed=0) -> the synthetic Episode i of make_dataset."""
    return _episode


@pytest.fixture(scope="session")
def make_dataset():
    """make_dataset(root, episodes=2, length=40, size=32, seed=0) -> root: `episodes` synthetic
    episodes (cameras front + wrist, 10-d state, 7-d action, two tasks, two families)."""
    return _dataset


@pytest.fixture(scope="session")
def make_backbone():
    """make_backbone(root, data, steps=3) -> root: a tiny native backbone pre-trained on `data`."""
    return _backbone


@pytest.fixture(scope="session")
def data_and_backbone(tmp_path_factory) -> tuple[Path, Path]:
    """The default 2-episode dataset and a tiny backbone on it, built once per session. Treat both
    as read-only (feature caches under the backbone are keyed by content, so sharing is safe)."""
    root = tmp_path_factory.mktemp("train-data")
    data = _dataset(root / "data")
    return data, _backbone(root / "bb", data)


# -- bundles and ports --------------------------------------------------------------------------

def _write_arrays(d: Path, n_ep: int = 12, t: int = 10, seed: int = 0, nan: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    n = n_ep * t
    tt = np.tile(np.linspace(0, 1, t), n_ep)
    states = np.stack([tt, np.sin(2 * tt), tt ** 2], 1) + 0.02 * rng.normal(size=(n, 3))
    scene = np.repeat(np.arange(n_ep) % 3, t)
    emb = np.concatenate([states @ rng.normal(size=(3, 8)), np.eye(3)[scene]], 1) + 0.1 * rng.normal(size=(n, 11))
    if nan:
        emb[5, 2] = np.nan
    paths = {}
    for k, v in dict(embeddings=emb.astype(np.float32), states=states.astype(np.float32),
                     episode=np.repeat(np.arange(n_ep), t), scene=scene).items():
        paths[k] = d / f"{k}.npy"
        np.save(paths[k], v)
    return paths


def _bundle_from_arrays(d: Path, name: str = "b.npz", **kw) -> tuple[int, Path]:
    p = _write_arrays(d, **kw)
    out = d / name
    rc = main(["bundle", "from-arrays", "--embeddings", str(p["embeddings"]), "--states", str(p["states"]),
               "--episode", str(p["episode"]), "--scene", str(p["scene"]), "--out", str(out),
               "--meta", '{"layer": "adapter"}'])
    return rc, out


@pytest.fixture(scope="session")
def write_arrays():
    """write_arrays(dir, n_ep=12, t=10, seed=0, nan=False) -> {key: .npy path}: the arrays
    `bundle_from_arrays` bundles (embeddings, states, episode, scene)."""
    return _write_arrays


@pytest.fixture(scope="session")
def bundle_from_arrays():
    """bundle_from_arrays(dir, name="b.npz", n_ep=12, t=10, seed=0, nan=False) -> (exit status,
    path): `rsclviz bundle from-arrays` on 12 x 10 samples whose embeddings follow the 3-d state
    and the scene (3 scenes, d = 11); `nan` puts one NaN in the embeddings."""
    return _bundle_from_arrays


@pytest.fixture(scope="session")
def free_port():
    """free_port() -> a TCP port on 127.0.0.1 that was free a moment ago."""
    def port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]
    return port
