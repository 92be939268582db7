import numpy as np
import pytest

from rsclviz.datasets.episode import Episode
from rsclviz.datasets.lerobot_v3 import write_dataset
from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.extract import reference_bundle


def synthetic_dataset(root, n_ep=4, t=12, size=16):
    rng = np.random.default_rng(0)
    eps = []
    for i in range(n_ep):
        state = rng.normal(size=(t, 10)).astype(np.float32)
        img = np.zeros((t, size, size, 3), dtype=np.uint8)
        img[:, : size // 2] = 40 * i  # top half: a per-episode colour; known block averages
        img[:, size // 2:] = np.arange(t, dtype=np.uint8)[:, None, None, None] * 10
        eps.append(Episode(index=i, task=["open the door", "reach the target"][i % 2],
                           features={"observation.state": state,
                                     "action": rng.normal(size=(t, 7)).astype(np.float32)},
                           images={"front": img, "wrist": 255 - img},
                           meta={"family": i % 2, "family_name": f"G{i % 2 + 1}", "variant": i,
                                 "task_name": ["open_door", "reach"][i % 2], "success": True}))
    write_dataset(root, eps, fps=20, progress=False)
    return eps


def test_proprio_and_pixel_references(tmp_path):
    eps = synthetic_dataset(tmp_path / "ds")
    ds = open_dataset(tmp_path / "ds")
    p = reference_bundle(ds, "proprio", stride=5)
    assert p.n == 4 * 3  # frames 0, 5, 10 of each 12-frame episode
    assert np.array_equal(p.frame[:3], [0, 5, 10])
    assert np.array_equal(p.embeddings, p.states)
    assert np.array_equal(p.states[3:6], eps[1].features["observation.state"][[0, 5, 10]])
    assert list(p.scene[:4:3]) == ["G1", "G2"] and p.task[3] == "reach the target"
    assert np.array_equal(p.groups, np.repeat([0, 1, 0, 1], 3))  # by task name
    assert p.meta["source"] == "reference:proprio" and p.meta["stride"] == 5
    px = reference_bundle(ds, "pixels", stride=5, pixel_size=2)
    assert px.embeddings.shape == (12, 2 * 2 * 2 * 3)  # two views of 2x2 RGB
    # episode 1, frame 5, view "front": top row 40/255, bottom row 50/255 (block means)
    front = px.embeddings[4, :12].reshape(2, 2, 3)
    assert np.allclose(front[0], 40 / 255) and np.allclose(front[1], 50 / 255)
    assert np.allclose(px.embeddings[4, 12:].reshape(2, 2, 3)[0], 215 / 255)


def test_reference_errors(tmp_path):
    synthetic_dataset(tmp_path / "ds")
    ds = open_dataset(tmp_path / "ds")
    with pytest.raises(RsclvizError, match="unknown reference"):
        reference_bundle(ds, "vlm")
    with pytest.raises(RsclvizError, match="not divisible"):
        reference_bundle(ds, "pixels", pixel_size=5)
