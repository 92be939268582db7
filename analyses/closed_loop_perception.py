"""Does a perceived-objects policy fail because its object estimates are wrong where it goes?

Runs a `perceived_objects` checkpoint in closed loop on the evaluation episodes of one task
(the same episodes, noise and chunks as `rsclviz evaluate`, batch 8) and, at every re-plan,
compares what the decoder reads, the frozen head's object position minus the TCP
(`rsclviz.model.readout`), with the simulator's truth (the observation's `objects`, the
oracle's coding). Only the task's own objects are scored: the reach target (3-d), the cube
(3-d) and place target (x-y) for pick_place, the handle (3-d) for open_door.

Reports, in cm, split by the episode's outcome:
- the error at the first re-plan (the arm at its start pose, as in the annotated bank frames);
- each episode's RMSE over its re-plans and its largest error;
- the error binned by how far the TCP truly is from the object (the approach);
- at the re-plan nearest the object and at the last one, how far the object truly is and how
  far the head says it is (a policy that goes where it is told ends about the head's error
  away; one that stops short while the head says how far it is has not used what it read).

`--feed truth` rolls the same model out with the simulator's positions of the task's own objects
in place of the head's estimates (the other objects' estimates, unused by the task, stay the
head's, as in training with `perceived_training = "truth"`); the tokens, state, noise and episodes
are unchanged, so its successes against `--feed head`'s split the failures into the head's and
the decoder's. The table still compares the head with the truth at each re-plan. With
`--truth-bias B --truth-noise N` (cm) the fed truth is off by a Gaussian offset of B cm per
coordinate, fixed for the episode, plus N cm drawn afresh at every re-plan (`truth_errors`): how
precise perception must be for this decoder, with errors that persist as a biased estimate's do
or that average out.

Usage:
    python analyses/closed_loop_perception.py --checkpoint RUN --task reach [--episodes 100]
        [--seed 0] [--execute 16] [--feed head|truth [--truth-bias CM] [--truth-noise CM]] [--out analyses/out]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from common import evaluation_rollouts, parser, write_markdown

DIST_BINS_CM = (0.0, 3.0, 6.0, 10.0, 20.0, np.inf)   # true TCP-object distance


def task_slices(task: str) -> dict[str, slice]:
    """The label slices of `task`'s own objects (`annotated.LABELS` order)."""
    from rsclviz.sim.annotated import LABELS, label_slices
    return {name: sl for (name, t, _), sl in zip(LABELS, label_slices().values()) if t == task}


def calls_table(calls: list[dict], slices: dict[str, slice]) -> dict[str, np.ndarray]:
    """Re-plan records [{"episode", "call", "perceived" [L], "true" [L]}] -> per object and call:
    error (cm) and true distance (cm) arrays, plus episode and call indices."""
    ep = np.array([c["episode"] for c in calls])
    k = np.array([c["call"] for c in calls])
    p = np.stack([c["perceived"] for c in calls])
    y = np.stack([c["true"] for c in calls])
    out = {"episode": ep, "call": k}
    for name, sl in slices.items():
        out[f"{name}_err"] = 100 * np.linalg.norm(p[:, sl] - y[:, sl], axis=1)
        out[f"{name}_dist"] = 100 * np.linalg.norm(y[:, sl], axis=1)
        out[f"{name}_said"] = 100 * np.linalg.norm(p[:, sl], axis=1)
    return out


def summary_rows(tab: dict[str, np.ndarray], success: dict[int, bool], name: str) -> list[list[str]]:
    """Rows (outcome, episodes, median first-call error, median episode RMSE, median episode max,
    median |true| and |said| distance at the re-plan nearest the object, and at the last re-plan)
    for one object."""
    e, ep, k = tab[f"{name}_err"], tab["episode"], tab["call"]
    rows = []
    for label, want in (("success", True), ("failure", False)):
        eps = [i for i, s in success.items() if s == want]
        if not eps:
            rows.append([name, label, "0"] + [""] * 7)
            continue
        first = [e[(ep == i) & (k == 0)][0] for i in eps]
        rmse = [np.sqrt(np.mean(e[ep == i] ** 2)) for i in eps]
        mx = [e[ep == i].max() for i in eps]
        last = [np.flatnonzero(ep == i)[np.argmax(k[ep == i])] for i in eps]
        near = [np.flatnonzero(ep == i)[np.argmin(tab[f"{name}_dist"][ep == i])] for i in eps]
        rows.append([name, label, str(len(eps))] + [f"{np.median(v):.2f}" for v in
                    (first, rmse, mx, tab[f"{name}_dist"][near], tab[f"{name}_said"][near],
                     tab[f"{name}_dist"][last], tab[f"{name}_said"][last])])
    return rows


def distance_rows(tab: dict[str, np.ndarray], name: str) -> list[list[str]]:
    """Error (RMSE, median; cm) of one object's re-plans binned by the true TCP distance."""
    e, d = tab[f"{name}_err"], tab[f"{name}_dist"]
    rows = []
    for lo, hi in zip(DIST_BINS_CM[:-1], DIST_BINS_CM[1:]):
        r = (d >= lo) & (d < hi)
        if r.any():
            rows.append([name, f"{lo:g}-{hi:g}", str(int(r.sum())), f"{np.sqrt(np.mean(e[r] ** 2)):.2f}",
                         f"{np.median(e[r]):.2f}"])
    return rows


def owners_mask(task: str) -> np.ndarray:
    """bool [L]: the label coordinates of `task`'s own objects."""
    from rsclviz.sim.annotated import label_mask

    return label_mask(task) > 0


def truth_errors(keys: list, dim: int, bias: float, noise: float, seed: int = 0) -> np.ndarray:
    """Offsets [B, dim] (m) added to the fed truth at re-plans `keys` [(episode seed, call)]: a
    N(0, bias^2) draw per episode and coordinate, the same at every call of the episode, plus a
    N(0, noise^2) draw per call; deterministic in (seed, episode, call), zero when both are 0."""
    out = np.zeros((len(keys), dim))
    for j, (episode, call) in enumerate(keys):
        if bias > 0:
            out[j] += np.random.default_rng([seed, int(episode), 0xB1A5]).normal(0.0, bias, dim)
        if noise > 0:
            out[j] += np.random.default_rng([seed, int(episode), int(call), 0x0015]).normal(0.0, noise, dim)
    return out


def truth_fed_policy(pol, owners: np.ndarray, seed: int, execute: int = 16, bias: float = 0.0,
                     noise: float = 0.0):
    """A BatchPolicy running the loaded perceived-objects policy `pol` as
    `rsclviz.evaluate.checkpoint_policy` does, except that the decoder reads the observation's
    true `objects` (objects - TCP, the readout's coding) where `owners` [L] is True, and the
    head's estimates elsewhere; `bias`, `noise` (m): `truth_errors` added to the truth."""
    import torch

    from rsclviz.evaluate import loaded_policy

    act, vla = loaded_policy(pol, execute, seed), pol.vla
    method = type(vla).decoder_state

    def fed(images, obs, texts, keys):
        truth = np.stack([o["objects"] for o in obs]).astype(np.float64)
        truth = torch.as_tensor(truth + truth_errors(keys, truth.shape[1], bias, noise, seed), dtype=torch.float32)
        own = torch.as_tensor(np.broadcast_to(owners, truth.shape).copy())
        # an instance attribute shadows the method for this call only (VLA.predict calls
        # self.decoder_state(tokens, state, owners=...): the task's owners, the same as `own`
        # for a perceived_own_task model); removed again whatever happens
        vla.decoder_state = lambda tokens, state, *_, **__: method(vla, tokens, state, truth, own)
        try:
            return act(images, obs, texts, keys)
        finally:
            del vla.decoder_state

    return fed


def run_episodes(checkpoint: Path, task: str, episodes: int, seed: int, feed: str = "head",
                 execute: int = 16, bias: float = 0.0, noise: float = 0.0):
    """Closed-loop rollouts recording the readout at every re-plan -> (results, calls); with
    feed "truth" the decoder reads the task's true objects (`truth_fed_policy`, off by `bias`
    and `noise` m)."""
    import torch

    from rsclviz.evaluate import eval_episodes, loaded_policy
    from rsclviz.errors import RsclvizError
    from rsclviz.policy import load_policy

    pol = load_policy(checkpoint)
    if pol.vla.readout is None:
        raise RsclvizError(f"{checkpoint}: not a perceived_objects model (no object readout)")
    act = (truth_fed_policy(pol, owners_mask(task), seed, execute, bias, noise) if feed == "truth"
           else loaded_policy(pol, execute, seed))
    cams = list(pol.backbone.cameras)
    calls: list[dict] = []
    index = {s.seed: s.index for s in eval_episodes(task, episodes, (0, 1, 2, 3), seed)}

    def recording(images, obs, texts, keys):
        img = np.stack([np.stack([im[c] for c in cams]) for im in images])
        with torch.inference_mode():
            tokens = pol.encode(img, list(texts))
            state = torch.as_tensor(np.stack([o["state"] for o in obs]), dtype=torch.float32)
            said = pol.vla.readout(tokens, state).numpy()
        for j, key in enumerate(keys):
            calls.append({"episode": index[key[0]], "call": key[1], "perceived": said[j],
                          "true": np.asarray(obs[j]["objects"], np.float64)})
        return act(images, obs, texts, keys)

    return evaluation_rollouts(pol, recording, task, episodes, seed)[1], calls


def main() -> None:
    import torch

    from rsclviz.io import write_json

    ap = parser(__doc__)
    ap.add_argument("--checkpoint", type=Path, required=True, help="a perceived_objects training run")
    ap.add_argument("--task", required=True, choices=("reach", "open_door", "pick_place"))
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (as `rsclviz evaluate --seed`)")
    ap.add_argument("--feed", default="head", choices=("head", "truth"),
                    help="what the decoder reads for the task's objects: the head's estimates, or the simulator's truth")
    ap.add_argument("--execute", type=int, default=16, help="actions executed per re-plan (as `rsclviz evaluate --execute`)")
    ap.add_argument("--truth-bias", type=float, default=0.0, help="with --feed truth: per-episode offset, cm (see above)")
    ap.add_argument("--truth-noise", type=float, default=0.0, help="with --feed truth: per-re-plan noise, cm (see above)")
    ap.add_argument("--name", default=None, help="output file stem (default closed_loop_perception_TASK[_truth[_bB_nN]])")
    args = ap.parse_args()
    if (args.truth_bias or args.truth_noise) and args.feed != "truth":
        ap.error("--truth-bias / --truth-noise perturb the fed truth: they need --feed truth")
    if args.truth_bias < 0 or args.truth_noise < 0 or args.execute < 1:
        ap.error("--truth-bias and --truth-noise must be >= 0 and --execute >= 1")
    torch.set_num_threads(2)
    results, calls = run_episodes(args.checkpoint, args.task, args.episodes, args.seed, args.feed, args.execute,
                                  args.truth_bias / 100, args.truth_noise / 100)
    success = {r["index"]: bool(r["success"]) for r in results}
    slices = task_slices(args.task)
    tab = calls_table(calls, slices)
    head = ["object", "outcome", "episodes", "error at first re-plan", "episode RMSE", "episode max",
            "nearest re-plan: true distance", "head's distance", "last re-plan: true distance", "head's distance"]
    rows = [r for name in slices for r in summary_rows(tab, success, name)]
    dist = [r for name in slices for r in distance_rows(tab, name)]
    n_ok = sum(success.values())
    stem = args.name or (f"closed_loop_perception_{args.task}" + ("_truth" if args.feed == "truth" else "")
                         + (f"_b{args.truth_bias:g}_n{args.truth_noise:g}" if args.truth_bias or args.truth_noise else ""))
    notes = [f"checkpoint {args.checkpoint}, task {args.task}, {len(results)} evaluation episodes of seed "
             f"{args.seed}, E = {args.execute}, decoder fed the {'simulator' if args.feed == 'truth' else 'head'}'s objects"
             + (f" off by {args.truth_bias:g} cm per episode and {args.truth_noise:g} cm per re-plan"
                if args.truth_bias or args.truth_noise else "") + ", "
             f"{n_ok} successes; medians over episodes; errors in cm (place target x-y)",
             "error by true TCP-object distance (cm), over all re-plans: "
             + "; ".join(f"{r[0]} {r[1]}: n {r[2]}, RMSE {r[3]}, median {r[4]}" for r in dist)]
    write_markdown(args.out / f"{stem}.md", f"Closed-loop head error, {args.task}", head, rows, notes)
    write_json(args.out / f"{stem}.json", {
        "checkpoint": str(args.checkpoint), "task": args.task, "seed": args.seed, "feed": args.feed,
        "execute": args.execute, "truth_bias_cm": args.truth_bias, "truth_noise_cm": args.truth_noise,
        "success": {str(k): v for k, v in success.items()},
        "calls": {k: v.tolist() for k, v in tab.items()},
        "perceived": [c["perceived"].tolist() for c in calls], "true": [c["true"].tolist() for c in calls]})
    print((args.out / f"{stem}.md").read_text())


if __name__ == "__main__":
    main()
