"""rsclviz: representation analysis for robot Vision-Language-Action policies.

Data flows one way: dataset -> backbone features -> model -> embeddings (bundle) -> metrics ->
report / plots / viewer. See README.md ("Architecture").
"""

from rsclviz.errors import RsclvizError

__version__ = "0.1.0"
__all__ = ["RsclvizError", "__version__"]
