"""`torchrun --nproc_per_node 2 -m rsclviz train` (gloo DDP on the CPU): 2 ranks x 32 give the
same first-step losses (and updates) as 1 process x 64."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from rsclviz.model.config import TrainConfig
from rsclviz.train.trainer import train


@pytest.mark.slow
@pytest.mark.parametrize("rscl", [True, False])
def test_two_ranks_match_one_process(tmp_path, rscl, data_and_backbone, free_port):
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
    data, bb = data_and_backbone
    cfg = TrainConfig.for_size("tiny", steps=2, batch_size=64, rscl=rscl)
    single = train(data, bb, tmp_path / "single", cfg, progress=False)

    env = os.environ | {"OMP_NUM_THREADS": "1"}
    cmd = [torchrun, "--nproc_per_node", "2", "--master_addr", "127.0.0.1", "--master_port",
           str(free_port()), "-m", "rsclviz", "train", "--data", str(data), "--backbone", str(bb),
           "--out", str(tmp_path / "ddp"), "--size", "tiny", "--steps", "2", "--batch-size", "64",
           "--rscl" if rscl else "--no-rscl", "--no-progress"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)   # a hang guard (the suite may run at low priority, .ci/run)
    assert p.returncode == 0, p.stderr[-2000:]
    ddp = json.loads((tmp_path / "ddp" / "summary.json").read_text())
    assert ddp["world"] == 2
    for key in ("fm", "rscl", "loss"):
        if single["first"][key] is None:
            assert ddp["first"][key] is None
        else:
            assert ddp["first"][key] == pytest.approx(single["first"][key], rel=1e-5, abs=1e-6), key
    a = load_file(str(tmp_path / "single" / "model.safetensors"))
    b = load_file(str(tmp_path / "ddp" / "model.safetensors"))
    assert all(torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6) for k in a)   # same updates too
