"""A run killed with SIGKILL and resumed reaches the same final weights as an uninterrupted run."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import torch
from safetensors.torch import load_file

from rsclviz.model.config import TrainConfig
from rsclviz.train.trainer import train

KILLED_RUN = r"""
import os, signal, sys, torch
torch.set_num_threads(1)
from rsclviz.model.config import TrainConfig
from rsclviz.train.trainer import train

def kill(step, rec):
    if step == 5:                       # after step 5, between checkpoints (3 and 6)
        os.kill(os.getpid(), signal.SIGKILL)

train(sys.argv[1], sys.argv[2], sys.argv[3], TrainConfig.for_size("tiny", steps=8, ckpt_every=3),
      progress=False, callback=kill)
"""


def test_sigkill_then_resume_matches_uninterrupted(tmp_path, data_and_backbone):
    data, bb = data_and_backbone
    cfg = TrainConfig.for_size("tiny", steps=8, ckpt_every=3)
    train(data, bb, tmp_path / "straight", cfg, progress=False)

    run = tmp_path / "killed"
    p = subprocess.run([sys.executable, "-c", KILLED_RUN, str(data), str(bb), str(run)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == -signal.SIGKILL, p.stderr
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["step"] == 3
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 5
    # debris of a checkpoint interrupted mid-write must not matter
    (run / "checkpoints" / ".step-00000006.abc.tmp").mkdir()
    s = train(data, bb, run, cfg, resume=True, progress=False)
    assert s["resumed_from"] == 3

    a, b = load_file(str(tmp_path / "straight" / "model.safetensors")), load_file(str(run / "model.safetensors"))
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 9))
    straight = [json.loads(x)["loss"] for x in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    resumed = [json.loads(x)["loss"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert straight == resumed
