"""ForestGlue: LightGlue / SuperGlue trained on forest data on frozen-extractor features.

``config`` (default_conf, load_config), ``extractor`` (the frozen extractor), ``data`` (labelled
feature datasets on homography pairs or pair sets, feature cache, collate), ``matcher`` (builders,
initialisations, training forward), ``losses``, ``task`` (the loop's task and
``train``), ``heldout`` (evaluation of a checkpoint against its controls), ``refine`` (refining a
pretrained matcher on the pose pairs of ``loaders/pose_pairs.py``: ``RefineTask``),
``refine_eval`` (its evaluation in the paper's form through the benchmark runner).
"""
