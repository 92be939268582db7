"""Reproduces the paper's Fig. 2 / Fig. 10: t-SNE of the "open the door" episodes across scenes,
pre-trained backbone vs RS-CL (with --action-only, the action-only model between them: the
comparison that tells RS-CL's effect from fine-tuning's), coloured by task progress and by
scene family."""

from __future__ import annotations

from common import load_report, parser


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--method", default="tsne", choices=("tsne", "umap", "pca"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--action-only", action="store_true",
                    help="add the action-only model's panel between the backbone and RS-CL")
    args = ap.parse_args()
    rep = load_report(args.run)
    from rsclviz.bundle import Bundle
    from rsclviz.report import bundle_phases
    from rsclviz.viz.figures import report_figures

    seed = (rep.get("seeds") or [args.seed])[0]
    keep = [("backbone", "pre-trained backbone"), ("rscl", "RS-CL")]
    if args.action_only:
        keep.insert(1, ("action_only", "action prediction only"))
    bundles = [Bundle.load(args.run / "bundles" / f"{k}-seed{seed}.npz") for k, _ in keep]
    rows = {r["name"]: r for r in rep["representations"]}
    sub = {**rep, "representations": [rows[n] for _, n in keep]}
    phases = bundle_phases(bundles, rep["protocol"]["n_phases"])
    paths = report_figures(bundles, sub, args.out / "tsne", methods=(args.method,), seed=args.seed,
                           phases=phases)
    print("wrote", ", ".join(str(p) for p in paths if "progress" in p.name or "scene" in p.name))


if __name__ == "__main__":
    main()
