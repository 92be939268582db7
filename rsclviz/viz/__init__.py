"""Visualisation: projections of embeddings (`rsclviz.viz.projection`) and the interactive Rerun
viewer (`rsclviz.viz.viewer`, imported lazily: it loads rerun-sdk).

    from rsclviz.viz import project
    xyz = project(bundle.embeddings, method="pca", dim=3)
"""

from rsclviz.viz.projection import cache_dir, project

__all__ = ["project", "cache_dir"]
