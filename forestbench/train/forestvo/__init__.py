"""ForestVO: the pose transformer trained on matched coordinates.

``config`` (default_conf, load_config), ``trainset`` (synthetic samples, the trainset builder,
the train/val split), ``task`` (the loop's task and ``train``).
"""
