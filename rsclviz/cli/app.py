"""The typer application object and its sub-command groups (commands live in sibling modules)."""

import typer

app = typer.Typer(
    name="rsclviz",
    help="Representation analysis for robot VLA policies (CKNNA, task-phase/scene KNN, plots, viewer).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

bundle_app = typer.Typer(help="Create and inspect embedding bundles (.npz).", no_args_is_help=True)
app.add_typer(bundle_app, name="bundle")

dataset_app = typer.Typer(help="Inspect LeRobot-format datasets.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
