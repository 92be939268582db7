"""End to end: the README's main job on the generated quick dataset (~40 s on 2 cores)."""

import json

import pytest

from rsclviz.cli import main


@pytest.mark.slow
def test_demo_writes_report_and_reuses_its_data(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RSCLVIZ_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    names = [r["name"] for r in rep["representations"]]
    assert names == ["raw pixels (8x8 RGB x 3 views)", "ground-truth proprioceptive state"]
    proprio = rep["representations"][1]
    assert proprio["cknna"]["value"] > 0.99  # the state against itself (eps keeps it < 1)
    for r in rep["representations"]:
        assert r["n_episodes"] == rep["dataset"]["episodes"] and r["scene_accuracy"] is not None
    assert (out / "bundles" / "pixels.npz").exists() and (out / "report.md").exists()
    for stem in ("measures", "tsne_progress", "tsne_scene"):
        assert (out / f"{stem}.png").stat().st_size > 5000 and (out / f"{stem}.pdf").exists()
    # a second run finds the dataset made with the same arguments and does not regenerate it
    stamp = (out / "data" / "meta" / "info.json").stat().st_mtime_ns
    assert main(["demo", "--out", str(out)]) == 0
    assert (out / "data" / "meta" / "info.json").stat().st_mtime_ns == stamp
    assert json.loads((out / "report.json").read_text())["representations"] == rep["representations"]
