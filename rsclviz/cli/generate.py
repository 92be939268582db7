"""CLI: `rsclviz generate` (MuJoCo demonstrations -> LeRobot dataset)."""

from rsclviz.cli.app import app  # noqa: F401
