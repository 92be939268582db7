"""Training samples: one per dataset frame t.

    data = TrainData.from_cache(ds, cache, horizon=16)
    b = data.batch(rows)      # rows: int array of sample indices
    b["tokens"]       float32 [B, N, d]   backbone tokens (from the cache, or re-encoded)
    b["state"]        float32 [B, S]      raw proprioceptive state q_t (with `oracle`, the task
                                          objects' true positions appended: S = 10 + LABEL_DIM)
    b["actions"]      float32 [B, H, A]   raw action chunk a_t .. a_{t+H-1}; past the episode end
                                          the last action is repeated ...
    b["valid"]        bool    [B, H]      ... and marked invalid (False), as are the entries
                                          recorded after a push (`push_valid`)
    b["next_action"]  float32 [B, A]      a_t (the "next single action" soft target)
    b["owners"]       bool    [B, O]      with `owners` set: the label coordinates of each frame's
                                          own task objects (perceived_training = "truth")

`global_rows(step, ...)` is the sampler: a fresh seeded permutation per epoch, consecutive global
batches, the last incomplete batch dropped; a function of (seed, step) only, so resuming and
splitting a global batch over ranks need no sampler state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from rsclviz.errors import RsclvizError

STATE_KEY, ACTION_KEY = "observation.state", "action"


def global_rows(step: int, batch_size: int, n: int, seed: int) -> np.ndarray:
    """Sample indices of the global batch for 1-based `step`."""
    if n < batch_size:
        raise RsclvizError(f"dataset has {n} frames, fewer than the batch size {batch_size}")
    per_epoch = n // batch_size
    epoch, k = divmod(step - 1, per_epoch)
    perm = np.random.default_rng([seed, epoch, 0x5eed]).permutation(n)
    return perm[k * batch_size:(k + 1) * batch_size]


@dataclass
class TrainData:
    states: np.ndarray          # [M, S]
    actions: np.ndarray         # [M, A]
    chunk: np.ndarray           # [M, H] int64 row of each chunk step (clamped to the episode end)
    valid: np.ndarray           # [M, H] bool
    episode: np.ndarray         # [M]
    frame: np.ndarray           # [M]
    tokens_fn: Callable[[np.ndarray], torch.Tensor]
    view_slices: list[tuple[int, int]]
    text_slice: tuple[int, int]
    owners: np.ndarray | None = None   # [M, O] bool: a frame's own task objects (perceived_training
    #                                    = "truth", `trainer.object_owners`); batches then carry it

    def __len__(self) -> int:
        return len(self.states)

    @staticmethod
    def _numeric(ds, order: list[tuple[int, int]] | None, horizon: int, oracle: bool = False):
        states, actions, chunk, valid, episode, frame = [], [], [], [], [], []
        at = 0
        if oracle:
            check_oracle_dataset(ds)
        for i in ds.episode_indices:
            ep = ds.load_episode(i, images=False)
            for key in (STATE_KEY, ACTION_KEY):
                if key not in ep.features:
                    raise RsclvizError(f"{ds.root}: no {key!r} feature")
            st = np.asarray(ep.features[STATE_KEY], np.float32).reshape(ep.length, -1)
            if oracle:
                st = _oracle_states(ds, i, ep, st)
            ac = np.asarray(ep.features[ACTION_KEY], np.float32).reshape(ep.length, -1)
            t = np.arange(ep.length)
            idx = t[:, None] + np.arange(horizon)[None]
            valid.append((idx < ep.length) & push_valid(ds.episode_meta(i).get("pushes"), ep.length, horizon))
            chunk.append(at + np.minimum(idx, ep.length - 1))
            states.append(st)
            actions.append(ac)
            episode.append(np.full(ep.length, i))
            frame.append(t)
            at += ep.length
        return (np.concatenate(states), np.concatenate(actions), np.concatenate(chunk),
                np.concatenate(valid), np.concatenate(episode), np.concatenate(frame))

    @classmethod
    def from_cache(cls, ds, cache, horizon: int, oracle: bool = False) -> "TrainData":
        st, ac, ch, va, ep, fr = cls._numeric(ds, None, horizon, oracle)
        if len(cache.rows) != len(st) or not (np.array_equal(cache.rows[:, 0], ep)
                                              and np.array_equal(cache.rows[:, 1], fr)):
            raise RsclvizError(f"{cache.path}: feature cache rows do not match {ds.root}")
        tokens = cache.tokens
        return cls(st, ac, ch, va, ep, fr, lambda rows: torch.from_numpy(np.asarray(tokens[rows])),
                   cache.view_slices, cache.text_slice)

    @classmethod
    def from_backbone(cls, ds, backbone, horizon: int, oracle: bool = False) -> "TrainData":
        """Re-encode the frames through the backbone at every batch (images held in memory)."""
        st, ac, ch, va, ep, fr = cls._numeric(ds, None, horizon, oracle)
        cams = list(backbone.cameras)
        imgs, texts = [], []
        for i in ds.episode_indices:
            e = ds.load_episode(i, images=True, cameras=cams)
            imgs.append(np.stack([e.images[c] for c in cams], axis=1))
            texts += [e.task] * e.length
        images = np.concatenate(imgs)
        text_slice, view_slices = backbone.layout(len(cams))

        def fn(rows: np.ndarray) -> torch.Tensor:
            return backbone.encode(torch.from_numpy(images[rows]), [texts[r] for r in rows]).tokens
        return cls(st, ac, ch, va, ep, fr, fn, view_slices, text_slice)

    def batch(self, rows: np.ndarray) -> dict[str, torch.Tensor]:
        rows = np.asarray(rows)
        return {"tokens": self.tokens_fn(rows),
                "state": torch.from_numpy(self.states[rows]),
                "actions": torch.from_numpy(self.actions[self.chunk[rows]]),
                "valid": torch.from_numpy(self.valid[rows]),
                "next_action": torch.from_numpy(self.actions[rows]),
                **({} if self.owners is None else {"owners": torch.from_numpy(self.owners[rows])})}


def check_oracle_dataset(ds) -> None:
    """Refuse (one line) a dataset whose episodes lack the generator's task layouts or the
    environment state, which `oracle_objects` reads. Metadata only, so the trainer runs it before
    any frame is encoded."""
    from rsclviz.sim.annotated import TASKS

    has_env = "observation.environment_state" in ds.features
    for i in ds.episode_indices:
        meta = ds.episode_meta(i)
        if not has_env or meta.get("task_name") not in TASKS or "layout" not in meta:
            raise RsclvizError(f"{ds.root}: oracle_objects needs a dataset made by `rsclviz generate` "
                               f"(episode {i} has no task layout or environment state)")


def push_valid(spans: list[list[int]] | None, length: int, horizon: int) -> np.ndarray:
    """bool [length, horizon]: False for chunk entry j of frame t when a push
    (`rsclviz.sim.pushes`, spans [start, stop) from the episode's metadata) was executed at a
    step in t .. t+j-1. Those recorded actions are the expert's commands at states the arm
    reached by being pushed, not by executing the chunk's earlier actions, so they are not a
    chunk the policy could execute; entry 0 (the expert's command at the frame's own state) always
    counts. All True without pushes."""
    from rsclviz.sim.pushes import pushed_steps

    before = np.concatenate([[0], np.cumsum(pushed_steps(spans, length))])   # pushes in steps < k
    t = np.arange(length)[:, None]
    stop = np.minimum(t + np.arange(horizon)[None], length)
    return before[stop] == before[t]


def _oracle_states(ds, i: int, ep, st: np.ndarray) -> np.ndarray:
    """Episode i's states [T, 10] -> [T, 10 + LABEL_DIM] with its task objects' true positions
    relative to the TCP (`rsclviz.sim.annotated.oracle_objects`, from the generator's metadata;
    `check_oracle_dataset` has passed)."""
    from rsclviz.sim.annotated import object_labels, oracle_objects

    meta = ds.episode_meta(i)
    env = np.asarray(ep.features["observation.environment_state"], np.float32).reshape(len(st), -1)
    labels, mask = object_labels(meta["task_name"], meta["layout"], env)
    return np.concatenate([st, oracle_objects(labels, mask, st)], axis=1)
