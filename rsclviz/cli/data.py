"""CLI: data generation (`generate`) and dataset inspection (`dataset info`)."""

from rsclviz.cli.app import app, dataset_app  # noqa: F401
