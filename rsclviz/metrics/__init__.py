"""The measures: CKNNA (and mutual-kNN, CKA), DTW task-phase labels, cross-episode KNN accuracy."""
