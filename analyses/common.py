"""Shared helpers of the analysis scripts: find a pipeline's outputs, write markdown tables.

Every script reads the outputs of `rsclviz pipeline` (default `runs/quick`; `--run DIR`) and
writes its table (markdown) and figure (PNG + PDF) into `analyses/out/` (`--out DIR`). The
paper's numbers are printed next to ours as anchors, never used to tune anything.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ROWS = ("pre-trained backbone", "action prediction only", "RS-CL", "ground-truth proprioceptive state")


def parser(description: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--run", type=Path, default=ROOT / "runs" / "quick",
                    help="output directory of `rsclviz pipeline` (default runs/quick)")
    ap.add_argument("--out", type=Path, default=ROOT / "analyses" / "out")
    return ap


def load_report(run: Path) -> dict:
    path = run / "report.json"
    if not path.is_file():
        sys.exit(f"{path}: not found; run `rsclviz pipeline --preset quick --out {run}` first")
    return json.loads(path.read_text())


def rows_by_name(report: dict) -> dict[str, dict]:
    return {r["name"]: r for r in report["representations"]}


def pct(entry: dict | None) -> str:
    """An accuracy entry as the report's table shows it."""
    from rsclviz.report import format_accuracy

    return format_accuracy(entry)


def write_markdown(path: Path, title: str, header: list[str], rows: list[list[str]], notes: list[str]) -> None:
    from rsclviz.io import write_text

    lines = [f"# {title}", ""] + table_lines(header, rows) + [""] + [f"- {n}" for n in notes]
    write_text(path, "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nwrote {path}")


def table_lines(header: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table's lines."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def provenance(report: dict, run: Path) -> str:
    p = report.get("pipeline", {})
    ds = p.get("dataset", {})
    if not ds and report.get("representations"):   # an `rsclviz analyze` report: its first row's extraction
        row = report["representations"][0]
        ds = {"episodes": row.get("n_episodes", "?"), "stride": (row.get("meta") or {}).get("stride", "?")}
    seeds = report.get("seeds") or p.get("config", {}).get("seeds")
    return (f"measured on {run} ({ds.get('episodes', '?')} episodes, stride {ds.get('stride', '?')}, "
            f"training seeds {seeds}); 95% bootstrap intervals over episodes")


def save_success_panels(fig, axes, tasks: list[str], path: Path) -> list[Path]:
    """Finish a row of per-task success panels (titles, a 0-100% y axis labelled on the first,
    the legend on the last), save it as PNG + PDF and close it; returns the written paths."""
    import matplotlib.pyplot as plt

    from rsclviz.viz.figures import save_figure

    for ax, task in zip(axes[0], tasks):
        ax.set_title(task)
        ax.set_ylim(-2, 102)
    axes[0][0].set_ylabel("success (%)")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)


def evaluation_rollouts(pol, policy, task: str, episodes: int, seed: int, batch: int = 8) -> tuple[list, list[dict]]:
    """`rsclviz evaluate`'s episodes of (task, evaluation seed), in its consecutive groups of
    `batch` (so outcomes match it), run with `policy` (a BatchPolicy, e.g. a wrapper around
    `rsclviz.evaluate.checkpoint_policy`) at the image size run `pol` was trained on ->
    (episode specs, one result per episode)."""
    from rsclviz.evaluate import _trained_image_size, eval_episodes, rollout_batch

    specs = eval_episodes(task, episodes, (0, 1, 2, 3), seed)
    size = _trained_image_size(pol.info)
    results: list[dict] = []
    for i in range(0, len(specs), batch):
        results += rollout_batch(policy, specs[i:i + batch], image_size=size)
    return specs, results
