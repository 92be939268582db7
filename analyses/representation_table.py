"""Reproduces the paper's Appendix F.2 table "KNN classification accuracy on the representation
space": scene-family accuracy and task-progress accuracy of the pre-trained backbone, the RS-CL
model and the ground-truth state (the action-only model is added for context)."""

from __future__ import annotations

from common import ROWS, load_report, parser, pct, provenance, rows_by_name, write_markdown

PAPER = {"pre-trained backbone": (99.6, 1.2), "RS-CL": (93.6, 22.9),
         "ground-truth proprioceptive state": (53.1, 25.6)}


def main() -> None:
    args = parser(__doc__).parse_args()
    rep = load_report(args.run)
    rows = rows_by_name(rep)
    table = []
    for name in ROWS:
        r = rows.get(name, {})
        paper = PAPER.get(name)
        table.append([name, pct(r.get("scene_accuracy")), pct(r.get("phase_accuracy")),
                      "n/a" if paper is None else f"{paper[0]:.1f} / {paper[1]:.1f}"])
    write_markdown(args.out / "representation_table.md", "KNN accuracy on the representation space (%)",
                   ["Representation", "scene acc. (ours)", "task-progress acc. (ours)",
                    "paper scene / progress (anchor)"], table,
                   [provenance(rep, args.run), "scene = the 4 scene families (the paper's G1-G4)"])


if __name__ == "__main__":
    main()
