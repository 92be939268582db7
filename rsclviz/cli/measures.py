"""CLI: embedding bundles (`bundle ...`) and the measures (`analyze`)."""

from rsclviz.cli.app import app, bundle_app  # noqa: F401
