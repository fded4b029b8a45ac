"""Training: one loop, two trainers (``forestbench train forestglue|forestvo``, ``cli/train.py``).

Package map (each module imports only those above it):

* ``ddp``: torchrun process group, rank-0 duties, the distributed batch sampler;
* ``checkpoint``: atomic checkpoint files, ``resume.pt``, the run identity, RNG state;
* ``config``: the one config loader (defaults <- TOML <- ``--set``; moved keys refused);
* ``loop``: :func:`~forestbench.train.loop.fit` and the :class:`~forestbench.train.loop.Task` a
  trainer supplies (build, prepare, batches, loss, validate, export); the ``[train]`` keys of
  every trainer (``loop.default_conf``);
* ``forestglue/``: ``extractor`` (the frozen ALIKED / SuperPoint of the baselines), ``data``
  (labelled feature datasets, their caches, ``collate``), ``losses``, ``matcher`` (builders,
  initialisations, the training forward layer by layer), ``heldout`` (evaluation of a checkpoint
  against its controls), ``config``, ``task`` (``ForestGlueTask``, ``train``), ``refine``
  (``RefineTask``: refining a pretrained matcher on synthetic forest pose pairs), ``refine_eval``
  (its paper-form evaluation through the benchmark runner);
* ``forestvo/``: ``trainset`` (the data sources, the trainset builder, the split), ``config``,
  ``task`` (``ForestVOTask``, ``train``).

Every module holds at most one ``default_conf`` (a comment on every key); a trainer's config
nests them. The synthetic data the trainers draw from is the data layer's:
``loaders/homography.py`` (homography pairs of any image folder), ``loaders/augment.py``
(photometric augmentation), ``loaders/synthetic_matches.py`` (ForestVO's correspondences),
``loaders/pose_pairs.py`` (the refinement's synthetic forest pose pair sets, split by forest).
Every run writes the same files (listed in ``loop``).
"""
