"""The shared file helpers: the atomic directory writer and file digests."""

from __future__ import annotations

import hashlib
import os
import stat

import pytest

from rsclviz.io import atomic_dir, file_sha256, umask_mode, update_hash


def test_atomic_dir_replaces_only_when_complete(tmp_path):
    target = tmp_path / "out"
    with atomic_dir(target) as tmp:
        (tmp / "a").write_text("1")
        assert not target.exists()
    assert (target / "a").read_text() == "1"
    assert stat.S_IMODE(os.stat(target).st_mode) == umask_mode(directory=True)   # not mkdtemp's 0700
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(target) as tmp:
            (tmp / "b").write_text("2")
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"] and os.listdir(target) == ["a"]
    with atomic_dir(target) as tmp:            # an existing directory is replaced as a whole
        (tmp / "c").write_text("3")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"] and os.listdir(target) == ["c"]


def test_file_digests_equal_hashlib_on_the_whole_bytes(tmp_path):
    data = os.urandom((1 << 18) * 3 + 17)      # several of file_digest's read buffers
    p = tmp_path / "f"
    p.write_bytes(data)
    assert file_sha256(p) == hashlib.sha256(data).hexdigest()
    h = hashlib.sha256(b"name\0")
    update_hash(h, p)
    update_hash(h, p)
    assert h.hexdigest() == hashlib.sha256(b"name\0" + data + data).hexdigest()
