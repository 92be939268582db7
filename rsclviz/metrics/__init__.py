"""The measures: CKNNA (and mutual-kNN, CKA), DTW task-phase labels, cross-episode KNN accuracy.

All neighbourhood measures share `neighbors.knn_graph` (exact, O(N k) memory, fixed tie rule).
"""

from rsclviz.metrics.cknna import CKNNAResult, NullResult, cka, cknna, cknna_null, mutual_knn
from rsclviz.metrics.knn import KNNResult, knn_accuracy, phase_accuracy, scene_accuracy
from rsclviz.metrics.neighbors import NeighborGraph, knn_graph
from rsclviz.metrics.phase import PhaseLabels, phase_labels

__all__ = [
    "CKNNAResult", "NullResult", "cka", "cknna", "cknna_null", "mutual_knn",
    "KNNResult", "knn_accuracy", "phase_accuracy", "scene_accuracy",
    "NeighborGraph", "knn_graph", "PhaseLabels", "phase_labels",
]
