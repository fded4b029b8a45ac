"""ForestGlue: LightGlue / SuperGlue trained on forest data on frozen-extractor features (modules: see
:mod:`forestbench.train`)."""
