"""`rsclviz pipeline`: reproduce the paper's representation analysis from nothing.

    generate data -> pre-train backbone -> (feature cache) -> train action-only and RS-CL models
    (same data, seed, steps) -> extract bundles -> analyze -> report + figures (+ Rerun recording)

Every stage writes its outputs atomically and records a stamp (`OUT/.stages/<stage>.json`: the
hash of its inputs and parameters). A stage whose outputs exist with a matching stamp is
skipped, so a killed pipeline resumes where it stopped (training itself resumes from its last
checkpoint). With several seeds, each seed trains its own pair of models on the same data and
backbone, and the report gives mean and spread per representation.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.io import file_sha256, write_json

PRESETS = ("quick", "paper")


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that determines the pipeline's results (not how many workers run it)."""

    preset: str = "quick"
    seeds: tuple[int, ...] = (0,)
    size: str = "small"              # model and backbone size ("tiny" for tests)
    steps: int | None = None         # training steps (default: the trainer's for `size`)
    pretrain_steps: int | None = None
    backbone_objective: str = "simclr"   # "simclr" or "grounding" (rsclviz.train.pretrain)
    train_settings: tuple[tuple[str, Any], ...] = ()  # TrainConfig fields for every model (seed, rscl: the pipeline's)
    stride: int | None = None        # extraction stride (default: 4 for quick, 16 for paper)
    episodes: int | None = None      # generator override (default: the preset's)
    tasks: str | None = None
    image_size: int = 96
    projections: tuple[str, ...] = ("tsne", "umap")
    n_perm: int = 200
    generator_seed: int = 0
    eval_episodes: int = 0           # closed-loop episodes per task and model (0: no evaluation)

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise RsclvizError(f"--preset must be one of {PRESETS}, got {self.preset!r}")
        if self.backbone_objective not in ("simclr", "grounding"):
            raise RsclvizError(f"backbone_objective must be simclr or grounding, got {self.backbone_objective!r}")
        if self.train_settings:
            from rsclviz.model.config import TrainConfig

            fixed = {"seed", "rscl"} & {k for k, _ in self.train_settings}
            if fixed:
                raise RsclvizError(f"train_settings: {', '.join(sorted(fixed))} are set by the pipeline")
            TrainConfig.for_size(self.size, **dict(self.train_settings))  # checked before any work
        if not self.seeds:
            raise RsclvizError("--seeds: give at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise RsclvizError(f"--seeds: duplicate seeds in {list(self.seeds)}")
        from rsclviz.model.config import SIZES
        from rsclviz.validate import MAX_SEED, check_choice, check_int

        check_choice("size", self.size, SIZES)
        for s in self.seeds:
            check_int("seeds", s, 0, MAX_SEED)
        for name, hi in (("steps", 10_000_000), ("pretrain_steps", 10_000_000), ("stride", None),
                         ("episodes", None)):
            if getattr(self, name) is not None:
                check_int(name, getattr(self, name), 1, hi)
        check_int("n_perm", self.n_perm, 1)
        check_int("eval_episodes", self.eval_episodes, 0)
        for m in self.projections:
            check_choice("projections", m, ("tsne", "umap", "pca"))

    def check(self) -> None:
        """Every value of every stage, before the first stage runs (generator arguments, backbone
        and training configs): a bad value never costs the stages before the one it reaches."""
        from rsclviz.model.backbone import BackboneConfig
        from rsclviz.model.config import TrainConfig

        self.generate_args()
        BackboneConfig.for_size(self.size, objective=self.backbone_objective,
                                **({"steps": self.pretrain_steps} if self.pretrain_steps else {}))
        for seed in self.seeds:
            TrainConfig.for_size(self.size, **{**dict(self.train_settings), "seed": seed,
                                               **({"steps": self.steps} if self.steps else {})})

    def generate_args(self):
        from rsclviz.sim.plan import make_args

        return make_args(preset=None if self.episodes else self.preset, episodes=self.episodes,
                         tasks=self.tasks, families=None, image_size=self.image_size,
                         seed=self.generator_seed, replay_from=None)

    @property
    def extract_stride(self) -> int:
        return self.stride if self.stride is not None else (4 if self.preset == "quick" else 16)


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _file_digest(path: Path) -> str | None:
    """sha256 of a file (None when absent): ties a stage to the exact weights it read."""
    return file_sha256(path)[:16] if path.is_file() else None


@dataclass
class Stages:
    """Stamps of finished stages under OUT/.stages (see module doc)."""

    out: Path
    log: Callable[[str], None] = field(default=lambda m: None)

    def _path(self, name: str) -> Path:
        return self.out / ".stages" / f"{name}.json"

    def done(self, name: str, inputs: Any, outputs: list[Path]) -> bool:
        p = self._path(name)
        if not p.is_file() or not all(o.exists() for o in outputs):
            return False
        try:  # a damaged marker (not JSON, not an object) means: not done
            return json.loads(p.read_text()).get("inputs") == _digest(inputs)
        except (OSError, ValueError, AttributeError, RecursionError):
            return False

    def mark(self, name: str, inputs: Any, extra: dict | None = None) -> None:
        write_json(self._path(name), {"inputs": _digest(inputs), **(extra or {})})

    def run(self, name: str, inputs: Any, outputs: list[Path], fn: Callable[[], Any]) -> bool:
        """Run `fn` unless the stage is done; returns True when it ran."""
        if self.done(name, inputs, outputs):
            self.log(f"[skip] {name}: outputs match their inputs")
            return False
        self.log(f"[run]  {name}")
        extra = fn()
        self.mark(name, inputs, extra if isinstance(extra, dict) else None)
        return True


def run_pipeline(out: str | os.PathLike, cfg: PipelineConfig, workers: int = 2,
                 progress: bool = True, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) the pipeline into `out`; returns the final report dict."""
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.extract import checkpoint_bundle, reference_bundle
    from rsclviz.train.pretrain import pretrain_backbone
    from rsclviz.model.config import TrainConfig
    from rsclviz.report import Protocol, build_report, write_report
    from rsclviz.sim.generate import generate
    from rsclviz.train.trainer import train
    from rsclviz.viz.figures import report_figures

    from rsclviz.io import check_output_dir
    from rsclviz.validate import MAX_WORKERS, check_int

    out = Path(out)
    cfg.check()
    check_int("workers", workers, 1, MAX_WORKERS)
    check_output_dir(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(out, log)
    write_json(out / "pipeline.json", {"config": asdict(cfg)})

    # 1. data
    data = out / "data"
    gen_args = cfg.generate_args()
    gen_inputs = gen_args.to_json()

    def stage_data():
        import shutil
        if data.exists():  # a finished dataset from other arguments: regenerate from scratch
            shutil.rmtree(data)
        r = generate(data, gen_args, workers=workers, progress=progress)
        return {"episodes": r.episodes, "frames": r.frames, "seconds": r.seconds}

    stages.run("data", gen_inputs, [data / "meta" / "info.json"], stage_data)
    ds = open_dataset(data)

    # 2. backbone (frozen "VLM", self-supervised on the camera frames only)
    backbone = out / "backbone"
    from rsclviz.model.backbone import BackboneConfig

    # the effective settings, so a changed default re-runs the stage instead of reusing it
    bb_inputs = {"data": gen_inputs, "size": cfg.size,
                 "config": asdict(BackboneConfig.for_size(
                     cfg.size, objective=cfg.backbone_objective,
                     **({"steps": cfg.pretrain_steps} if cfg.pretrain_steps else {})))}

    def stage_backbone():
        import shutil
        if backbone.exists():
            shutil.rmtree(backbone)
        return pretrain_backbone(data, backbone, size=cfg.size, steps=cfg.pretrain_steps,
                                 progress=progress, objective=cfg.backbone_objective, workers=workers)

    stages.run("backbone", bb_inputs, [backbone], stage_backbone)

    # 3. training: action-only and RS-CL per seed
    runs: dict[tuple[str, int], Path] = {}
    for seed in cfg.seeds:
        for kind, rscl in (("action_only", False), ("rscl", True)):
            run = out / "runs" / f"{kind}-seed{seed}"
            overrides: dict[str, Any] = {**dict(cfg.train_settings), "rscl": rscl, "seed": seed}
            if cfg.steps is not None:
                overrides["steps"] = cfg.steps
            tcfg = TrainConfig.for_size(cfg.size, **overrides)
            t_inputs = {"backbone": bb_inputs, "config": tcfg.to_json()}

            def stage_train(run=run, tcfg=tcfg):
                # a killed run resumes from its last checkpoint (same final weights)
                s = train(data, backbone, run, tcfg, resume=run.exists(),
                          cache_dir=out / "cache", progress=progress)
                return {"summary": {k: v for k, v in s.items() if isinstance(v, (int, float, str))}}

            stages.run(f"train-{kind}-seed{seed}", t_inputs, [run / "model.safetensors"], stage_train)
            runs[(kind, seed)] = run

    # 4. bundles
    stride = cfg.extract_stride
    bundle_dir = out / "bundles"
    named: dict[int, list[tuple[str, Path]]] = {}
    for seed in cfg.seeds:
        rows = [("pre-trained backbone", "backbone", runs[("action_only", seed)], "backbone"),
                ("action prediction only", "action_only", runs[("action_only", seed)], "adapter"),
                ("RS-CL", "rscl", runs[("rscl", seed)], "adapter")]
        named[seed] = []
        for title, key, run, layer in rows:
            path = bundle_dir / f"{key}-seed{seed}.npz"
            e_inputs = {"weights": _file_digest(run / "model.safetensors"), "layer": layer,
                        "stride": stride, "data": gen_inputs}

            def stage_extract(run=run, layer=layer, path=path, title=title):
                b = checkpoint_bundle(run, ds, layer=layer, stride=stride, progress=progress)
                dataclasses.replace(b, meta={**b.meta, "name": title}).save(path)

            stages.run(f"extract-{key}-seed{seed}", e_inputs, [path], stage_extract)
            named[seed].append((title, path))
    proprio = bundle_dir / "proprio.npz"

    def stage_proprio():
        reference_bundle(ds, "proprio", stride=stride, progress=progress).save(proprio)

    stages.run("extract-proprio", {"stride": stride, "data": gen_inputs}, [proprio], stage_proprio)

    # 5. closed-loop evaluation (optional): both models on the identical initial states
    evals: dict[str, dict] = {}
    if cfg.eval_episodes > 0:
        from rsclviz.evaluate import BATCH, EVAL_PROTOCOL, evaluate, summarize, write_eval

        for (kind, seed), run in runs.items():
            target = out / "eval" / f"{kind}-seed{seed}"
            ev_inputs = {"weights": _file_digest(run / "model.safetensors"), "n": cfg.eval_episodes,
                         "tasks": list(gen_args.tasks), "protocol": EVAL_PROTOCOL, "batch": BATCH}

            def stage_eval(run=run, target=target, seed=seed):
                per_task = [evaluate(run, t, episodes=cfg.eval_episodes, seed=seed, workers=workers,
                                     progress=progress) for t in gen_args.tasks]
                for t, r in zip(gen_args.tasks, per_task):
                    write_eval(target / t, r)
                allr = summarize([e for r in per_task for e in r["per_episode"]],
                                 task=gen_args.tasks[0], run=str(run))
                write_eval(target, allr)

            stages.run(f"eval-{kind}-seed{seed}", ev_inputs, [target / "eval.json"], stage_eval)
            res = json.loads((target / "eval.json").read_text())
            evals.setdefault(kind, {})[seed] = {"success_rate": res["success_rate"], "ci95": res["ci95"],
                                                "episodes": res["episodes"]}

    # 6. analysis
    from rsclviz.bundle import Bundle

    from rsclviz.report import bundle_phases

    protocol = Protocol(n_perm=cfg.n_perm, seed=cfg.seeds[0])
    loaded = {seed: [Bundle.load(p) for _, p in named[seed]] + [Bundle.load(proprio)] for seed in cfg.seeds}
    # task phases once for all bundles (they share the dataset's states): report, figures, viewer
    flat = iter(bundle_phases([b for s in cfg.seeds for b in loaded[s]], protocol.n_phases))
    phases = {s: [next(flat) for _ in loaded[s]] for s in cfg.seeds}
    per_seed = {}
    for seed in cfg.seeds:
        per_seed[seed] = build_report(loaded[seed], protocol, phases=phases[seed])
    report = per_seed[cfg.seeds[0]] if len(cfg.seeds) == 1 else aggregate_seeds(per_seed)
    titles = {"action_only": "action prediction only", "rscl": "RS-CL"}
    for row in report["representations"]:
        for kind, title in titles.items():
            if row["name"] == title and kind in evals:
                rates = [evals[kind][s]["success_rate"] for s in cfg.seeds]
                first = evals[kind][cfg.seeds[0]]
                row["success"] = {"value": float(np.mean(rates)), "ci95": first["ci95"],
                                  "episodes": first["episodes"], "seeds": rates}
    report["pipeline"] = {"config": asdict(cfg), "dataset": {"path": os.fspath(data),
                          "episodes": ds.num_episodes, "frames": ds.num_frames, "stride": stride},
                          "runs": {f"{k}-seed{s}": os.fspath(p) for (k, s), p in runs.items()}}
    for (kind, seed), run in runs.items():
        summ = run / "summary.json"
        if summ.is_file():
            report["pipeline"].setdefault("training", {})[f"{kind}-seed{seed}"] = json.loads(summ.read_text())
    write_report(out, report)
    first = loaded[cfg.seeds[0]]
    report_figures(first, per_seed[cfg.seeds[0]], out, methods=cfg.projections, seed=cfg.seeds[0],
                   phases=phases[cfg.seeds[0]])

    # 7. Rerun recording (the viewer), when available
    from rsclviz.viz import require_rerun

    try:
        require_rerun("viewer.rrd")
    except RsclvizError as e:
        log(f"[skip] {e}")
    else:
        from rsclviz.viz import viewer

        rrd = out / "viewer.rrd"
        view = viewer.prepare(first, dataset=ds, report=per_seed[cfg.seeds[0]], seed=cfg.seeds[0],
                              n_phases=protocol.n_phases, phases=phases[cfg.seeds[0]])
        viewer.save_recording(view, rrd)
        log(f"[ok]   viewer: {rrd}")
    return report


def aggregate_seeds(per_seed: dict[int, dict]) -> dict:
    """One report whose numbers are the mean over seeds, with `std` and the per-seed values.

    Rows are matched by index (every seed's report lists the same representations in the same
    order). The main values (CKNNA, CKNNA cross-episode, phase and scene accuracy) become the mean
    over seeds with a sibling `value_std` (and `value_seeds`, except cross-episode); every other
    field (intervals, nulls, chance levels) is the first seed's.
    """
    seeds = sorted(per_seed)
    base = json.loads(json.dumps(per_seed[seeds[0]], default=float))
    for i, row in enumerate(base["representations"]):
        rows = [per_seed[s]["representations"][i] for s in seeds]
        for key, sub in (("cknna", "value"), ("phase_accuracy", "value"), ("scene_accuracy", "value")):
            vals = [r[key][sub] for r in rows if r.get(key) and r[key].get(sub) is not None]
            if not vals or row.get(key) is None:
                continue
            row[key][sub] = float(np.mean(vals))
            row[key][f"{sub}_std"] = float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0
            row[key][f"{sub}_seeds"] = vals
        ce = [r["cknna"]["cross_episode"]["value"] for r in rows]
        row["cknna"]["cross_episode"]["value"] = float(np.mean(ce))
        row["cknna"]["cross_episode"]["value_std"] = float(np.std(ce, ddof=1)) if len(ce) > 1 else 0.0
    base["seeds"] = seeds
    return base
