"""Reproduces the paper's Fig. "Alignment to proprioceptive states": CKNNA (k = 10, Huh et al.)
between each representation and the robot state, here with its permutation null and the
cross-episode variant."""

from __future__ import annotations

from common import ROWS, load_report, parser, provenance, rows_by_name, write_markdown


def main() -> None:
    args = parser(__doc__).parse_args()
    rep = load_report(args.run)
    rows = rows_by_name(rep)
    table = []
    for name in ROWS:
        c = rows.get(name, {}).get("cknna")
        if not c:
            table.append([name, "n/a", "n/a", "n/a"])
            continue
        std = f" ± {c['value_std']:.3f}" if "value_std" in c else ""
        null = c.get("null") or {}
        table.append([name, f"{c['value']:.3f}{std}", f"{c['cross_episode']['value']:.3f}",
                      f"{null.get('mean', float('nan')):.3f} (p={null.get('p_value', float('nan')):.3f})"])
    write_markdown(args.out / "cknna.md", "CKNNA with the proprioceptive state",
                   ["Representation", "CKNNA", "CKNNA cross-episode", "null mean (p)"], table,
                   [provenance(rep, args.run),
                    "paper: RS-CL raises CKNNA over the action-only model (figure, no table)"])
    from rsclviz.viz.figures import measures_figure

    measures_figure(rep, args.out / "cknna")


if __name__ == "__main__":
    main()
