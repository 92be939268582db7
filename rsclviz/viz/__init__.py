"""Visualisation: projections of embeddings (`rsclviz.viz.projection`) and the interactive Rerun
viewer (`rsclviz.viz.viewer_data` what it shows, `rsclviz.viz.viewer` the Rerun transport: its
functions import rerun-sdk, an optional extra, when they run).

    from rsclviz.viz import project
    xyz = project(bundle.embeddings, method="pca", dim=3)
"""

from rsclviz.errors import RsclvizError
from rsclviz.viz.projection import cache_dir, project

__all__ = ["project", "cache_dir", "require_rerun", "MIN_RERUN"]

# rerun-sdk is an extra (rsclviz[viewer]): from 0.23.2 to 0.44 it needs numpy >= 2 and from 0.22
# on pyarrow >= 18, which Isaac-GR00T's environment (numpy < 2, pyarrow 14) cannot hold.
MIN_RERUN = (0, 24)


def require_rerun(what: str = "the viewer") -> None:
    """RsclvizError (one line, what to install) when rerun-sdk is missing or older than 0.24."""
    try:
        import rerun
    except ImportError:
        raise RsclvizError(f"{what} needs rerun-sdk >= 0.24, which is not installed here: "
                           "pip install 'rsclviz[viewer]' (or rerun-sdk)") from None
    version = getattr(rerun, "__version__", "0.0")
    parts = tuple(int(x) for x in version.split(".")[:2] if x.isdigit())
    if parts < MIN_RERUN:
        raise RsclvizError(f"{what} needs rerun-sdk >= 0.24; this environment has {version}: "
                           "pip install -U 'rerun-sdk>=0.24'")
