import json

import numpy as np
import pytest

from rsclviz.bundle import Bundle
from rsclviz.errors import RsclvizError


def arrays(n_ep=5, t=8, d=6, s=3, seed=0):
    rng = np.random.default_rng(seed)
    n = n_ep * t
    return dict(embeddings=rng.normal(size=(n, d)).astype(np.float32),
                states=rng.normal(size=(n, s)).astype(np.float32),
                episode=np.repeat(np.arange(n_ep), t), frame=np.tile(np.arange(t) * 3, n_ep))


def test_round_trip_with_optional_keys(tmp_path):
    a = arrays()
    task = np.repeat(np.array(["open door", "reach", "reach", "open door", "reach"]), 8)
    b = Bundle(**a, scene=np.repeat(np.array(["G1", "G2", "G1", "G3", "G4"]), 8), task=task,
               meta={"source": "test", "layer": "adapter"})
    path = b.save(tmp_path / "b.npz")
    c = Bundle.load(path)
    for k in ("embeddings", "states", "episode", "frame", "scene", "task"):
        assert np.array_equal(getattr(b, k), getattr(c, k))
    assert c.embeddings.dtype == np.float32 and c.episode.dtype == np.int64
    assert c.meta == {"source": "test", "layer": "adapter"}
    assert c.group is None
    assert np.array_equal(c.groups, np.repeat([0, 1, 1, 0, 1], 8))  # default: by task
    assert c.name == "b"


def test_default_group_without_task_is_single():
    assert np.all(Bundle(**arrays()).groups == 0)


@pytest.mark.parametrize("change,msg", [
    (lambda a: a.update(embeddings=np.where(np.arange(a["embeddings"].size).reshape(a["embeddings"].shape) == 7,
                                            np.nan, a["embeddings"])), "key 'embeddings': 1 non-finite"),
    (lambda a: a.update(states=a["states"][:-1]), "key 'states': has 39 rows, expected 40"),
    (lambda a: a.update(episode=a["episode"].astype(np.float64)), "key 'episode': expected an integer"),
    (lambda a: a.update(frame=a["frame"][::-1].copy()), "key 'frame': not strictly increasing"),
    (lambda a: a.update(embeddings=a["embeddings"][:, 0]), "key 'embeddings': expected 2-D"),
    (lambda a: a.update(scene=np.arange(40)), "key 'scene': changes within episode"),
    (lambda a: a.update(task=np.zeros(40)), "key 'task': expected str"),
])
def test_validation_names_key_and_problem(change, msg):
    a = arrays()
    change(a)
    with pytest.raises(RsclvizError, match=msg):
        Bundle(**a)


def test_load_rejects_unknown_missing_and_pickled_keys(tmp_path):
    a = arrays()
    np.savez(tmp_path / "u.npz", **a, extra=np.zeros(3))
    with pytest.raises(RsclvizError, match=r"unknown key\(s\) \['extra'\]"):
        Bundle.load(tmp_path / "u.npz")
    np.savez(tmp_path / "m.npz", embeddings=a["embeddings"])
    with pytest.raises(RsclvizError, match="missing required key"):
        Bundle.load(tmp_path / "m.npz")
    np.savez(tmp_path / "p.npz", **a, scene=np.array([{"x": 1}] * 40, dtype=object))
    with pytest.raises(RsclvizError, match="pickled|unpickling"):
        Bundle.load(tmp_path / "p.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(RsclvizError, match="junk.npz"):
        Bundle.load(tmp_path / "junk.npz")
    with pytest.raises(RsclvizError, match="no such file"):
        Bundle.load(tmp_path / "absent.npz")


def test_bad_meta(tmp_path):
    a = arrays()
    np.savez(tmp_path / "b.npz", **a, meta=np.array("{not json"))
    with pytest.raises(RsclvizError, match="key 'meta': not valid JSON"):
        Bundle.load(tmp_path / "b.npz")


def test_require_k():
    b = Bundle(**arrays(n_ep=2, t=6))
    b.require(8)
    with pytest.raises(RsclvizError, match="too few for `k=9`"):
        b.require(9)


def test_save_is_atomic(tmp_path, monkeypatch):
    b = Bundle(**arrays())

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(RuntimeError):
        b.save(tmp_path / "b.npz")
    assert list(tmp_path.iterdir()) == []


def test_select_keeps_validity():
    b = Bundle(**arrays(), meta=json.dumps({"name": "x"}))
    sub = b.select(np.flatnonzero(b.episode < 2))
    assert sub.n == 16 and sub.n_episodes == 2 and sub.name == "x"


def test_outputs_get_the_usual_permissions_not_mkstemp_private_ones(tmp_path):
    import os
    import stat

    from rsclviz.io import umask_mode

    path = Bundle(**arrays()).save(tmp_path / "b.npz")
    assert stat.S_IMODE(os.stat(path).st_mode) == umask_mode()
