"""ForestVO: the pose transformer trained on matched coordinates (modules: see :mod:`forestbench.train`)."""
