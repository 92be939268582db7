"""Check by hand that the real LeRobot loads a dataset written by rsclviz (not a pytest module).

Run it with the Python of a separate venv that has lerobot (never a dependency of rsclviz):

    python3 -m venv /tmp/lerobot-venv && /tmp/lerobot-venv/bin/pip install lerobot
    HF_HUB_OFFLINE=1 /tmp/lerobot-venv/bin/python tests/lerobot_check.py DIR [--make]

`--make` first writes a small synthetic dataset at DIR with rsclviz (3 episodes, 2 cameras,
32x32; `--files-mb 0.02` splits it into one data file per episode). The script then opens DIR with `LeRobotDataset(repo_id="local/x", root=DIR)` and with
rsclviz's reader, and verifies for every frame that LeRobot returns the same episode/frame/global
index, timestamp, task string, numeric features (exactly) and camera images (float32 [3, H, W]
in [0, 1], equal to rsclviz's uint8 / 255); then an episode subset, `delta_timestamps` (which
uses the episodes metadata) and a DataLoader batch. Exits 1 with a message on the first mismatch.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # rsclviz from this checkout


def make_dataset(root: Path, files_mb: float) -> None:
    from rsclviz.datasets import Episode, write_dataset

    rng = np.random.default_rng(0)
    state_names = ([f"eef_pos_{a}" for a in "xyz"] + [f"eef_rot6d_{k}" for k in range(6)]
                   + ["gripper"])

    def episodes():
        for i in range(3):
            t = 6 + 3 * i
            yield Episode(
                index=i, task=["open the cabinet door", "pick the cube"][i % 2],
                features={"observation.state": rng.standard_normal((t, 10)).astype(np.float32),
                          "action": rng.standard_normal((t, 7)).astype(np.float32)},
                images={cam: rng.integers(0, 256, (t, 32, 32, 3), dtype=np.uint8)
                        for cam in ("left", "wrist")},
                meta={"family": "G1", "variant": i, "success": bool(i % 2)})

    write_dataset(root, episodes(), fps=20, feature_names={"observation.state": state_names},
                  progress=False, overwrite=True, data_files_size_in_mb=files_mb)


def fail(msg: str) -> None:
    print(f"FAIL: {msg}")
    sys.exit(1)


def check(root: Path) -> None:
    import lerobot
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from rsclviz.datasets import open_dataset

    if os.environ.get("HF_HUB_OFFLINE") != "1":
        print("note: HF_HUB_OFFLINE is not 1; a broken dataset would make lerobot try the hub")
    ours = open_dataset(root)
    ds = LeRobotDataset(repo_id="local/x", root=root)
    n_files = len(list((root / "data").rglob("*.parquet")))
    print(f"lerobot {lerobot.__version__}, torch {torch.__version__}; dataset {root} "
          f"({ours.version}, {ours.num_episodes} episodes, {ours.num_frames} frames, "
          f"{n_files} data files)")
    if len(ds) != ours.num_frames or ds.num_episodes != ours.num_episodes:
        fail(f"lerobot has {len(ds)} frames / {ds.num_episodes} episodes, rsclviz "
             f"{ours.num_frames} / {ours.num_episodes}")
    lr_tasks = list(ds.meta.tasks.index)
    if lr_tasks != ours.tasks:
        fail(f"task strings differ: lerobot {lr_tasks} vs {ours.tasks}")
    cam_keys = {cam: ours.camera_key(cam) for cam in ours.cameras}
    if sorted(ds.meta.camera_keys) != sorted(cam_keys.values()):
        fail(f"camera keys differ: {ds.meta.camera_keys} vs {sorted(cam_keys.values())}")

    n, max_img_err, cast = 0, 0.0, set()
    for frame in ours.iter_frames():
        item = ds[n]
        for key in ("episode_index", "frame_index", "index"):
            if int(item[key]) != frame[key]:
                fail(f"frame {n}: {key} {int(item[key])} != {frame[key]}")
        if abs(float(item["timestamp"]) - frame["timestamp"]) > 1e-6:
            fail(f"frame {n}: timestamp {float(item['timestamp'])} != {frame['timestamp']}")
        if item["task"] != frame["task"]:
            fail(f"frame {n}: task {item['task']!r} != {frame['task']!r}")
        for key in ours.feature_keys:
            got, want = item[key].numpy(), np.asarray(frame[key])
            if got.dtype != want.dtype:
                # lerobot's hf_transform_to_torch makes every float torch's default float32
                if not (got.dtype == np.float32 and want.dtype.kind == "f"):
                    fail(f"frame {n}: {key} is {got.dtype}, stored {want.dtype}")
                cast.add(f"{key} ({want.dtype})")
                want = want.astype(got.dtype)
            if got.shape != want.shape or not np.array_equal(got, want):
                fail(f"frame {n}: {key} differs ({got.dtype} {got.shape} vs "
                     f"{want.dtype} {want.shape})")
        for cam, key in cam_keys.items():
            img = item[key]
            want = torch.from_numpy(frame["images"][cam]).permute(2, 0, 1).float() / 255
            if img.dtype != torch.float32 or tuple(img.shape) != tuple(want.shape):
                fail(f"frame {n}: {key} is {img.dtype} {tuple(img.shape)}, want float32 "
                     f"{tuple(want.shape)}")
            if float(img.min()) < 0 or float(img.max()) > 1:
                fail(f"frame {n}: {key} values outside [0, 1]")
            max_img_err = max(max_img_err, float((img - want).abs().max()))
        n += 1
    if n != len(ds):
        fail(f"rsclviz yielded {n} frames, lerobot has {len(ds)}")
    if max_img_err > 1e-6:
        fail(f"images differ from rsclviz uint8/255 by up to {max_img_err}")
    print(f"ok: all {n} frames: episode/frame/global index, timestamp, task string, "
          f"{len(ours.feature_keys)} numeric features exact ({', '.join(ours.feature_keys)})")
    if cast:
        print(f"note: lerobot returns float32 for {', '.join(sorted(cast))}; equal after the cast")
    print(f"ok: {len(cam_keys)} cameras float32 [3, H, W] in [0, 1], max |lerobot - ours/255| = "
          f"{max_img_err:g} ({', '.join(f'{c} {ours.camera_resolution(c)}' for c in cam_keys)})")
    print(f"ok: tasks {lr_tasks}")

    stats = ds.meta.stats
    for key in ds.meta.features:
        if key not in stats:
            fail(f"meta.stats has no entry for {key}")
    for key in cam_keys.values():
        if tuple(np.asarray(stats[key]["mean"]).shape) != (3, 1, 1):
            fail(f"meta.stats[{key}]['mean'] has shape {np.asarray(stats[key]['mean']).shape}")
    print(f"ok: meta.stats for all {len(ds.meta.features)} features (images per channel [3,1,1])")

    last = ours.episode_indices[-1]
    sub = LeRobotDataset(repo_id="local/x", root=root, episodes=[last])
    if len(sub) != ours.episode_length(last) or int(sub[0]["episode_index"]) != last:
        fail(f"episodes=[{last}] gives {len(sub)} frames, want {ours.episode_length(last)}")
    print(f"ok: episodes=[{last}] subset loads its {len(sub)} frames")

    fps = ours.fps
    key = "action" if "action" in ours.feature_keys else ours.feature_keys[0]
    dt = LeRobotDataset(repo_id="local/x", root=root, delta_timestamps={key: [-1 / fps, 0, 1 / fps]})
    first_len = ours.episode_length(ours.episode_indices[0])
    item = dt[first_len - 1]  # last frame of episode 0: next step is padding
    pad = item[f"{key}_is_pad"].tolist()
    if pad != [False, False, True]:
        fail(f"delta_timestamps padding at the end of episode 0 is {pad}")
    values = ours.load_episode(ours.episode_indices[0], images=False).features[key]
    if not np.array_equal(item[key].numpy()[:2], values[-2:]):
        fail("delta_timestamps window differs from the stored values")
    print(f"ok: delta_timestamps on {key!r} respect episode boundaries (dataset_from/to_index)")

    import torch.utils.data

    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4, shuffle=False)))
    shapes = {k: tuple(v.shape) for k, v in batch.items() if isinstance(v, torch.Tensor)}
    print(f"ok: DataLoader batch {shapes}")
    print("PASS")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path)
    parser.add_argument("--make", action="store_true", help="first write a synthetic dataset")
    parser.add_argument("--files-mb", type=float, default=100,
                        help="with --make: data file size limit (e.g. 0.02 -> one file per episode)")
    args = parser.parse_args()
    if args.make:
        make_dataset(args.root, args.files_mb)
    check(args.root)


if __name__ == "__main__":
    main()
