"""`rsclviz pipeline`: reproduce the paper's representation analysis from nothing.

    generate data -> pre-train backbone -> (feature cache) -> train an action-only model and an
    RS-CL model per loss reduction (same data, seed, steps) -> extract bundles -> analyze ->
    report + figures (+ Rerun recording)

Every stage writes its outputs atomically and records a stamp (`OUT/.stages/<stage>.json`: the
hash of its inputs and parameters). A stage whose outputs exist with a matching stamp is
skipped, so a killed pipeline resumes where it stopped (training itself resumes from its last
checkpoint). With several seeds, each seed trains its own models on the same data and
backbone, and the report gives mean and spread per representation.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from concurrent.futures import as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from rsclviz.bundle import Bundle
from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.evaluate import BATCH, EVAL_PROTOCOL, evaluate, summarize, wilson, write_eval
from rsclviz.extract import checkpoint_bundle, reference_bundle
from rsclviz.io import check_output_dir, file_sha256, write_json
from rsclviz.model.backbone import POSITIVES, BackboneConfig, load_backbone
from rsclviz.model.config import SIZES, TrainConfig
from rsclviz.report import Protocol, build_report, bundle_phases, write_report
from rsclviz.sim.generate import generate
from rsclviz.sim.plan import make_args
from rsclviz.train.checkpoint import CONFIG, latest_checkpoint, read_config
from rsclviz.train.pretrain import pretrain_backbone
from rsclviz.train.trainer import build_cache, train
from rsclviz.validate import MAX_SEED, MAX_WORKERS, check_choice, check_int
from rsclviz.viz import require_rerun
from rsclviz.viz.figures import report_figures
from rsclviz.viz.viewer import save_recording
from rsclviz.viz.viewer_data import prepare
from rsclviz.workers import spawn_pool

PRESETS = ("quick", "paper")
# The backbone's pre-training options a `--backbone-config` TOML may set (pretrain_backbone's
# keyword arguments; objective and positives have their own options, cameras come from the data).
BACKBONE_SETTINGS = ("steps", "batch_size", "seed", "scenes", "coords", "jitter", "detect",
                     "keypoints", "locate", "fuse", "image_size", "own_arm", "own_noise")
# The models a seed trains, by RS-CL reduction: kind (run and bundle names), report row, the
# TrainConfig fields the pipeline sets. "mean" averages L_RS-CL over the anchors (the trainer's
# default), "sum" sums it as the paper's equation is written (batch_size times stronger).
ACTION_ONLY = ("action_only", "action prediction only", {"rscl": False})
RSCL_MODELS = {"mean": ("rscl", "RS-CL", {"rscl": True, "rscl_reduction": "mean"}),
               "sum": ("rscl_sum", "RS-CL (sum over anchors)", {"rscl": True, "rscl_reduction": "sum"})}


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that determines the pipeline's results (not how many workers run it)."""

    preset: str = "quick"
    seeds: tuple[int, ...] = (0,)
    size: str = "small"              # model and backbone size ("tiny" for tests)
    steps: int | None = None         # training steps (default: the trainer's for `size`)
    pretrain_steps: int | None = None
    backbone_objective: str = "simclr"   # "simclr" or "grounding" (rsclviz.train.pretrain)
    backbone_positives: str = "frame"    # simclr's pairs: "frame" or "episode" (BackboneConfig.positives)
    train_settings: tuple[tuple[str, Any], ...] = ()  # TrainConfig fields for every model (seed, rscl: the pipeline's)
    backbone_settings: tuple[tuple[str, Any], ...] = ()  # pre-training options (BACKBONE_SETTINGS)
    stride: int | None = None        # extraction stride (default: 4 for quick, 16 for paper)
    episodes: int | None = None      # generator override (default: the preset's)
    tasks: str | None = None
    image_size: int = 96
    expert: str = "scripted"         # the generator's expert (rsclviz.sim.rollout.EXPERTS)
    pushes: float = 0.0              # the feedback expert's push rate (rsclviz.sim.pushes)
    projections: tuple[str, ...] = ("tsne", "umap")
    n_perm: int = 200
    generator_seed: int = 0
    eval_episodes: int = 0           # closed-loop episodes per task and model (0: no evaluation)
    eval_execute: int = 16           # actions executed per predicted chunk of 16 before re-planning
    rscl_reductions: tuple[str, ...] = ("mean",)   # one RS-CL model per reduction (RSCL_MODELS)

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise RsclvizError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        if self.backbone_objective not in ("simclr", "grounding"):
            raise RsclvizError(f"backbone_objective must be simclr or grounding, got {self.backbone_objective!r}")
        check_choice("backbone_positives", self.backbone_positives, POSITIVES)
        check_choice("size", self.size, SIZES)
        if self.train_settings:
            fixed = {"seed", "rscl", "rscl_reduction"} & {k for k, _ in self.train_settings}
            if fixed:
                raise RsclvizError(f"train_settings: {', '.join(sorted(fixed))} "
                                   f"{'is' if len(fixed) == 1 else 'are'} set by the pipeline"
                                   + (" (choose it with `rscl_reductions`)" if "rscl_reduction" in fixed else ""))
            if dict(self.train_settings).get("oracle_objects"):
                raise RsclvizError("train_settings: oracle_objects is an action-only diagnostic the "
                                   "pipeline does not run (it trains RS-CL models too): use `rsclviz train`")
            if dict(self.train_settings).get("perceived_objects") and self.backbone_objective != "grounding":
                raise RsclvizError("train_settings: perceived_objects reads the grounding backbone's head: "
                                   "set backbone_objective = grounding (--backbone-objective grounding)")
            TrainConfig.for_size(self.size, **dict(self.train_settings))  # checked before any work
        if not self.seeds:
            raise RsclvizError("seeds: give at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise RsclvizError(f"seeds: duplicate seeds in {list(self.seeds)}")
        for s in self.seeds:
            check_int("seeds", s, 0, MAX_SEED)
        for name, hi in (("steps", 10_000_000), ("pretrain_steps", 10_000_000), ("stride", None),
                         ("episodes", None)):
            if getattr(self, name) is not None:
                check_int(name, getattr(self, name), 1, hi)
        unknown = sorted({k for k, _ in self.backbone_settings} - set(BACKBONE_SETTINGS))
        if unknown:
            raise RsclvizError(f"backbone_settings: unknown {', '.join(unknown)} (expected some of "
                               f"{', '.join(BACKBONE_SETTINGS)}; objective and positives have their own options)")
        self.backbone_config()  # types and ranges, before any work
        check_int("n_perm", self.n_perm, 1)
        if not self.rscl_reductions or len(set(self.rscl_reductions)) != len(self.rscl_reductions):
            raise RsclvizError(f"rscl_reductions: give each of {', '.join(RSCL_MODELS)} at most once, "
                               f"at least one, got {list(self.rscl_reductions)}")
        for r in self.rscl_reductions:
            check_choice("rscl_reductions", r, tuple(RSCL_MODELS))
        check_int("eval_episodes", self.eval_episodes, 0)
        check_int("eval_execute", self.eval_execute, 1, 16)
        for m in self.projections:
            check_choice("projections", m, ("tsne", "umap", "pca"))

    def check(self) -> None:
        """Every value of every stage, before the first stage runs (generator arguments, backbone
        and training configs): a bad value never costs the stages before the one it reaches."""
        self.generate_args()
        self.backbone_config()
        for seed in self.seeds:
            TrainConfig.for_size(self.size, **{**dict(self.train_settings), "seed": seed,
                                               **({"steps": self.steps} if self.steps else {})})

    def backbone_kwargs(self) -> dict[str, Any]:
        """pretrain_backbone's options: the backbone settings, `pretrain_steps` over their steps."""
        kw = {**dict(self.backbone_settings), "objective": self.backbone_objective,
              "positives": self.backbone_positives}
        if self.pretrain_steps:
            kw["steps"] = self.pretrain_steps
        return kw

    def backbone_config(self) -> BackboneConfig:
        """The backbone's pre-training settings (validated)."""
        return BackboneConfig.for_size(self.size, **self.backbone_kwargs())

    def generate_args(self):
        return make_args(preset=None if self.episodes else self.preset, episodes=self.episodes,
                         tasks=self.tasks, families=None, image_size=self.image_size,
                         seed=self.generator_seed, replay_from=None, expert=self.expert,
                         pushes=self.pushes)

    def models(self) -> list[tuple[str, str, dict[str, Any]]]:
        """(kind, report row, pipeline-set TrainConfig fields) of the models each seed trains."""
        return [ACTION_ONLY] + [RSCL_MODELS[r] for r in self.rscl_reductions]

    @property
    def extract_stride(self) -> int:
        return self.stride if self.stride is not None else (4 if self.preset == "quick" else 16)


def config_from_json(d: dict) -> PipelineConfig:
    """The PipelineConfig of a pipeline.json's "config" (JSON lists back to tuples; a field this
    version does not know is dropped, one it added since takes its default)."""
    fields = {f.name for f in dataclasses.fields(PipelineConfig)}
    kw: dict[str, Any] = {}
    for k, v in d.items():
        if k not in fields:
            continue
        if k in ("train_settings", "backbone_settings"):
            v = tuple(tuple(kv) for kv in v)
        elif isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    return PipelineConfig(**kw)


def evaluation_inputs(cfg: PipelineConfig, run: Path, tasks: Sequence[str]) -> dict:
    """The inputs an evaluation stage's stamp is a digest of: the weights, episodes, tasks and
    protocol (`execute` only when it is not the default 16, so evaluations made before the
    option stay valid)."""
    inputs = {"weights": _file_digest(run / "model.safetensors"), "n": cfg.eval_episodes,
              "tasks": list(tasks), "protocol": EVAL_PROTOCOL, "batch": BATCH}
    if cfg.eval_execute != 16:
        inputs["execute"] = cfg.eval_execute
    return inputs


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

    def skip(self, name: str, inputs: Any, outputs: list[Path]) -> bool:
        """True (and logged) when the stage is done."""
        if self.done(name, inputs, outputs):
            self.log(f"[skip] {name}: outputs match their inputs")
            return True
        return False

    def run(self, name: str, inputs: Any, outputs: list[Path], fn: Callable[[], Any]) -> bool:
        """Run `fn` unless the stage is done; returns True when it ran."""
        if self.skip(name, inputs, outputs):
            return False
        self.log(f"[run]  {name}")
        extra = fn()
        self.mark(name, inputs, extra if isinstance(extra, dict) else None)
        return True


def run_pipeline(out: str | os.PathLike, cfg: PipelineConfig, workers: int = 2,
                 progress: bool = True, log: Callable[[str], None] = print, train_jobs: int = 1) -> dict:
    """Run (or resume) the pipeline into `out`; returns the final report dict. `train_jobs`
    models train at once, one process each (the trainer uses one thread: one core per model);
    the weights are the same as when they train one after another."""
    out = Path(out)
    cfg.check()
    check_int("workers", workers, 1, MAX_WORKERS)
    check_int("train_jobs", train_jobs, 1, MAX_WORKERS)
    check_output_dir(out)
    out.mkdir(parents=True, exist_ok=True)
    job = _Job(out, cfg, Stages(out, log), workers, progress, log, train_jobs)
    write_json(out / "pipeline.json", {"config": asdict(cfg)})

    data, gen_args = _data_stage(job)                                    # 1. data
    ds = open_dataset(data)
    gen_inputs = gen_args.to_json()
    backbone, bb_inputs = _backbone_stage(job, data, gen_inputs)         # 2. backbone
    runs = _training_stages(job, data, backbone, bb_inputs)              # 3. training
    named, proprio = _extraction_stages(job, ds, runs, gen_inputs)       # 4. bundles
    evals = _evaluation_stages(job, runs, gen_args) if cfg.eval_episodes > 0 else {}  # 5. (optional)
    bundles = {seed: [Bundle.load(p) for _, p in named[seed]] + [Bundle.load(proprio)]
               for seed in cfg.seeds}
    protocol = Protocol(n_perm=cfg.n_perm, seed=cfg.seeds[0])
    # task phases once for all bundles (they share the dataset's states): report, figures, viewer
    flat = iter(bundle_phases([b for s in cfg.seeds for b in bundles[s]], protocol.n_phases))
    phases = {s: [next(flat) for _ in bundles[s]] for s in cfg.seeds}
    per_seed, report = _report(job, ds, runs, bundles, phases, protocol, evals)   # 6. analysis
    s0 = cfg.seeds[0]
    report_figures(bundles[s0], per_seed[s0], out, methods=cfg.projections, seed=s0, phases=phases[s0])
    _viewer(job, bundles[s0], ds, per_seed[s0], protocol.n_phases, phases[s0])    # 7. Rerun recording
    return report


@dataclass
class _Job:
    """What every stage of one pipeline run needs."""
    out: Path
    cfg: PipelineConfig
    stages: Stages
    workers: int
    progress: bool
    log: Callable[[str], None]
    train_jobs: int = 1


def _data_stage(job: _Job):
    """OUT/data: the generated LeRobot dataset; returns its path and the generator arguments."""
    cfg, data = job.cfg, job.out / "data"
    gen_args = cfg.generate_args()

    def stage_data():
        if data.exists():  # a finished dataset from other arguments: regenerate from scratch
            shutil.rmtree(data)
        r = generate(data, gen_args, workers=job.workers, progress=job.progress)
        return {"episodes": r.episodes, "frames": r.frames, "seconds": r.seconds}

    job.stages.run("data", gen_args.to_json(), [data / "meta" / "info.json"], stage_data)
    return data, gen_args


def _backbone_stage(job: _Job, data: Path, gen_inputs: dict) -> tuple[Path, dict]:
    """OUT/backbone: the frozen "VLM", self-supervised on the camera frames only; returns its
    path and the stage's inputs (the training stages depend on them)."""
    cfg, backbone = job.cfg, job.out / "backbone"
    # the effective settings, so a changed default re-runs the stage instead of reusing it
    bb_inputs = {"data": gen_inputs, "size": cfg.size, "config": asdict(cfg.backbone_config())}

    def stage_backbone():
        if backbone.exists():
            shutil.rmtree(backbone)
        return pretrain_backbone(data, backbone, size=cfg.size, progress=job.progress,
                                 workers=job.workers, **cfg.backbone_kwargs())

    job.stages.run("backbone", bb_inputs, [backbone], stage_backbone)
    return backbone, bb_inputs


def _training_stages(job: _Job, data: Path, backbone: Path, bb_inputs: dict) -> dict[tuple[str, int], Path]:
    """OUT/runs/<kind>-seed<s>: an action-only model and one RS-CL model per reduction per seed,
    `job.train_jobs` at a time."""
    cfg, out = job.cfg, job.out
    runs: dict[tuple[str, int], Path] = {}
    todo = []   # (stage name, inputs, run directory, TrainConfig) of the models still to train
    for seed in cfg.seeds:
        for kind, _, fields in cfg.models():
            run = out / "runs" / f"{kind}-seed{seed}"
            overrides: dict[str, Any] = {**dict(cfg.train_settings), **fields, "seed": seed}
            if cfg.steps is not None:
                overrides["steps"] = cfg.steps
            tcfg = TrainConfig.for_size(cfg.size, **overrides)
            t_inputs = {"backbone": bb_inputs, "config": tcfg.to_json()}
            runs[(kind, seed)] = run
            name = f"train-{kind}-seed{seed}"
            if not job.stages.skip(name, t_inputs, [run / "model.safetensors"]):
                todo.append((name, t_inputs, run, tcfg))
    if job.train_jobs == 1 or len(todo) == 1:
        for name, t_inputs, run, tcfg in todo:
            job.log(f"[run]  {name}")
            job.stages.mark(name, t_inputs, _logged(job, _train_model(data, backbone, run, tcfg, out / "cache", job.progress)))
    elif todo:
        # the tokens are encoded once, here, with the trainer's threads; the workers open them.
        # OUT/runs exists first: a fresh run that fails removes what it made, from the first
        # directory it created on, which must not be a folder its siblings share
        build_cache(data, backbone, out / "cache", threads=todo[0][3].threads, progress=job.progress)
        (out / "runs").mkdir(parents=True, exist_ok=True)
        with spawn_pool(min(job.train_jobs, len(todo))) as pool:
            futures = {}
            try:
                for name, t_inputs, run, tcfg in todo:
                    job.log(f"[run]  {name} (in a worker process)")
                    futures[pool.submit(_train_model, data, backbone, run, tcfg, out / "cache", False)] = (name, t_inputs)
                for fut in as_completed(futures):
                    name, t_inputs = futures[fut]
                    job.stages.mark(name, t_inputs, _logged(job, fut.result()))
                    job.log(f"[done] {name}")
            except BrokenProcessPool:
                raise RsclvizError("a training worker process died (out of memory?); rerun to resume "
                                   "(finished models are kept, the others resume from their checkpoints)") from None
    return runs


def _logged(job: _Job, result: dict) -> dict:
    if result.get("note"):
        job.log(f"[keep] {result['note']}")
    return result


def _train_model(data: Path, backbone: Path, run: Path, tcfg: TrainConfig, cache_dir: Path,
                 progress: bool) -> dict:
    """One training stage's work (top level, so that a worker process can run it). What an
    interrupted stage left resumes from its last checkpoint (same final weights); a run that
    finished before its stage was stamped is kept as it is; a run made from other inputs (its
    config or backbone differs: the stage's inputs changed) is removed and trained afresh."""
    if run.exists() and _made_from_other_inputs(run, tcfg, backbone):
        shutil.rmtree(run)
    s = _finished_summary(run, tcfg)
    out: dict[str, Any] = {}
    if s is None:
        s = train(data, backbone, run, tcfg, resume=run.exists(), cache_dir=cache_dir, progress=progress)
    elif (kept := _checkpoint_config(run)[1]) is not None and any(
            getattr(kept, k) != getattr(tcfg, k) for k in BOOKKEEPING):
        out["note"] = (f"{run}: kept the finished run, whose checkpoints were written every "
                       f"{kept.ckpt_every} steps ({kept.keep_checkpoints} kept), not as the train config "
                       "asks; train into a new --out for other checkpoints")
    return out | {"summary": {k: v for k, v in s.items() if isinstance(v, (int, float, str))}}


# TrainConfig fields that decide which checkpoints are kept, never the weights (a test trains with
# two cadences and compares the bytes): a run differing only in them is kept (the pipeline says so).
# log_every is not one: the reports average the last logged records.
BOOKKEEPING = ("ckpt_every", "keep_checkpoints")


def _model_fields(cfg: TrainConfig) -> dict:
    return {k: v for k, v in cfg.to_json().items() if k not in BOOKKEEPING}


def _checkpoint_config(run: Path) -> tuple[dict, TrainConfig | None]:
    """(saved config.json, its TrainConfig) of RUN's last checkpoint; ({}, None) without one.
    Raises RsclvizError / OSError / ValueError when it cannot be read."""
    ck = latest_checkpoint(run)
    return ({}, None) if ck is None else read_config(ck / CONFIG)


def _made_from_other_inputs(run: Path, tcfg: TrainConfig, backbone: Path) -> bool:
    """True when RUN's last checkpoint holds another config than `tcfg` (BOOKKEEPING aside), was
    trained on another backbone, or cannot be read (a run without a checkpoint yet starts afresh
    anyway)."""
    try:
        saved, cfg = _checkpoint_config(run)
    except (RsclvizError, OSError, ValueError):
        return True
    if cfg is None:
        return False
    fingerprint = (saved.get("backbone") or {}).get("fingerprint")
    return _model_fields(cfg) != _model_fields(tcfg) or fingerprint != load_backbone(backbone).fingerprint


def _finished_summary(run: Path, tcfg: TrainConfig) -> dict | None:
    """RUN/summary.json when RUN finished all of `tcfg`'s steps (trainer writes it last), else None."""
    try:
        s = json.loads((run / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) and s.get("steps") == tcfg.steps and (run / "model.safetensors").is_file() else None


def _extraction_stages(job: _Job, ds, runs: dict, gen_inputs: dict) -> tuple[dict[int, list[tuple[str, Path]]], Path]:
    """OUT/bundles: per seed the backbone bundle and one per trained model (report row name,
    path), and the ground-truth state reference."""
    cfg, stride, bundle_dir = job.cfg, job.cfg.extract_stride, job.out / "bundles"
    named: dict[int, list[tuple[str, Path]]] = {}
    for seed in cfg.seeds:
        rows = [("pre-trained backbone", "backbone", runs[("action_only", seed)], "backbone")]
        rows += [(title, kind, runs[(kind, seed)], "adapter") for kind, title, _ in cfg.models()]
        named[seed] = []
        for title, key, run, layer in rows:
            path = bundle_dir / f"{key}-seed{seed}.npz"
            e_inputs = {"weights": _file_digest(run / "model.safetensors"), "layer": layer,
                        "stride": stride, "data": gen_inputs}

            def stage_extract(run=run, layer=layer, path=path, title=title):
                b = checkpoint_bundle(run, ds, layer=layer, stride=stride, progress=job.progress)
                dataclasses.replace(b, meta={**b.meta, "name": title}).save(path)

            job.stages.run(f"extract-{key}-seed{seed}", e_inputs, [path], stage_extract)
            named[seed].append((title, path))
    proprio = bundle_dir / "proprio.npz"

    def stage_proprio():
        reference_bundle(ds, "proprio", stride=stride, progress=job.progress).save(proprio)

    job.stages.run("extract-proprio", {"stride": stride, "data": gen_inputs}, [proprio], stage_proprio)
    return named, proprio


def _evaluation_stages(job: _Job, runs: dict, gen_args) -> dict[str, dict]:
    """OUT/eval/<kind>-seed<s>: closed-loop success of every model, `cfg.eval_execute` actions
    executed per chunk; the models of training seed s meet the identical initial states (those of
    evaluation seed s). Returns {kind: {seed: success rate, ci95, episodes}}."""
    cfg, evals = job.cfg, {}
    for (kind, seed), run in runs.items():
        target = job.out / "eval" / f"{kind}-seed{seed}"
        ev_inputs = evaluation_inputs(cfg, run, gen_args.tasks)

        def stage_eval(run=run, target=target, seed=seed):
            # the summary goes first: a stage killed while it rewrites the per-task files never
            # leaves a matching stamp and summary beside another evaluation's per-task files
            (target / "eval.json").unlink(missing_ok=True)
            per_task = [evaluate(run, t, episodes=cfg.eval_episodes, seed=seed, workers=job.workers,
                                 execute=cfg.eval_execute, progress=job.progress) for t in gen_args.tasks]
            for t, r in zip(gen_args.tasks, per_task):
                write_eval(target / t, r)
            allr = summarize([e for r in per_task for e in r["per_episode"]],
                             task=gen_args.tasks[0], run=str(run), execute=cfg.eval_execute)
            write_eval(target, allr)

        job.stages.run(f"eval-{kind}-seed{seed}", ev_inputs, [target / "eval.json"], stage_eval)
        res = json.loads((target / "eval.json").read_text())
        evals.setdefault(kind, {})[seed] = {"success_rate": res["success_rate"], "ci95": res["ci95"],
                                            "episodes": res["episodes"], "successes": res["successes"]}
    return evals


def pooled_success(per_seed: list[dict]) -> dict:
    """One report entry from each seed's {successes, episodes}: successes pooled
    over the seeds with the Wilson 95% interval of the pooled count, and each seed's rate.
    (Seed s's models meet the initial states of evaluation seed s, so the pool is seeds x
    episodes trials of one protocol on as many initial states; a mean rate shown with one seed's
    interval would mix two quantities.)"""
    k = sum(int(e["successes"]) for e in per_seed)
    n = sum(int(e["episodes"]) for e in per_seed)
    return {"value": k / n if n else float("nan"), "ci95": list(wilson(k, n)), "episodes": n,
            "successes": k, "seeds": [int(e["successes"]) / int(e["episodes"]) for e in per_seed]}


def _report(job: _Job, ds, runs: dict, bundles: dict[int, list[Bundle]], phases: dict[int, list],
            protocol: Protocol, evals: dict[str, dict]) -> tuple[dict[int, dict], dict]:
    """The report per seed and the written report (their mean over seeds, success rates and the
    pipeline's provenance): OUT/report.json + report.md."""
    cfg = job.cfg
    per_seed = {seed: build_report(bundles[seed], protocol, phases=phases[seed]) for seed in cfg.seeds}
    report = per_seed[cfg.seeds[0]] if len(cfg.seeds) == 1 else aggregate_seeds(per_seed)
    titles = {kind: title for kind, title, _ in cfg.models()}
    for row in report["representations"]:
        for kind, title in titles.items():
            if row["name"] == title and kind in evals:
                row["success"] = pooled_success([evals[kind][s] for s in cfg.seeds])
    report["pipeline"] = {"config": asdict(cfg), "dataset": {"path": os.fspath(job.out / "data"),
                          "episodes": ds.num_episodes, "frames": ds.num_frames, "stride": cfg.extract_stride},
                          "runs": {f"{k}-seed{s}": os.fspath(p) for (k, s), p in runs.items()}}
    for (kind, seed), run in runs.items():
        summ = run / "summary.json"
        if summ.is_file():
            report["pipeline"].setdefault("training", {})[f"{kind}-seed{seed}"] = json.loads(summ.read_text())
    write_report(job.out, report)
    return per_seed, report


def _viewer(job: _Job, bundles: list[Bundle], ds, report: dict, n_phases: int, phases: list) -> None:
    """OUT/viewer.rrd, the Rerun recording of the first seed; skipped (one line in the log)
    without rerun-sdk, the optional `viewer` extra."""
    try:
        require_rerun("viewer.rrd")
    except RsclvizError as e:
        job.log(f"[skip] {e}")
        return
    rrd = job.out / "viewer.rrd"
    view = prepare(bundles, dataset=ds, report=report, seed=job.cfg.seeds[0], n_phases=n_phases,
                   phases=phases)
    save_recording(view, rrd)
    job.log(f"[ok]   viewer: {rrd}")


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
