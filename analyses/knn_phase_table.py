"""Reproduces the paper's Table "KNN task-phase classification accuracy" (Sec. 3.3): cross-scene
KNN (k = 5) task-phase accuracy of the pre-trained backbone, the action-only model, the RS-CL
model and the ground-truth state, with the DTW phase labels of Appendix B.3."""

from __future__ import annotations

from common import ROWS, load_report, parser, pct, provenance, rows_by_name, write_markdown

PAPER = {"pre-trained backbone": 1.2, "action prediction only": 20.3, "RS-CL": 22.9,
         "ground-truth proprioceptive state": 25.6}


def main() -> None:
    args = parser(__doc__).parse_args()
    rep = load_report(args.run)
    rows = rows_by_name(rep)
    table = [[name, pct(rows.get(name, {}).get("phase_accuracy")),
              f"{100 * rows[name]['phase_accuracy']['chance_prior']:.1f}" if name in rows else "n/a",
              f"{PAPER[name]:.1f}"] for name in ROWS]
    write_markdown(args.out / "knn_phase_table.md", "KNN task-phase accuracy (%)",
                   ["Features", "rsclviz (ours)", "prior chance", "paper (RoboCasa, anchor)"], table,
                   [provenance(rep, args.run), "paper: Table 'KNN task-phase classification accuracy'"])
    from rsclviz.viz.figures import measures_figure

    measures_figure(rep, args.out / "knn_phase_measures")


if __name__ == "__main__":
    main()
