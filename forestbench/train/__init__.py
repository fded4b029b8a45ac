"""Training: one loop and its trainers (``forestbench train forestglue|forestglue-refine|forestvo``).

Package map (each module imports only those above it):

* ``ddp``: torchrun process group, rank-0 duties, the distributed batch sampler;
* ``checkpoint``: atomic checkpoint files, ``resume.pt``, the run identity, RNG state;
* ``config``: the one config loader (defaults <- TOML <- ``--set``; moved keys refused);
* ``loop``: :func:`~forestbench.train.loop.fit`, the :class:`~forestbench.train.loop.Task` a
  trainer supplies (build, prepare, schedule, batches, loss, validate, export, close) and its
  :class:`~forestbench.train.loop.Schedule` (a run counted in optimiser steps; one learning-rate
  schedule); the ``[train]`` keys of every trainer (``loop.default_conf``, ``loop.steps_conf``);
* ``forestglue/``: ``extractor`` (the frozen ALIKED / SuperPoint of the baselines), ``data``
  (labelled feature datasets, their caches, ``collate``), ``losses``, ``matcher`` (builders,
  initialisations, the training forward layer by layer), ``config`` (and ``epoch_schedule``: a
  recipe in epochs as the loop's steps), ``task`` (the parts every ForestGlue task shares:
  ``MatcherModels``, ``compute_loss``, ``validate``; ``ForestGlueTask``, ``train``), ``refine``
  (``RefineTask``: refining a pretrained matcher on synthetic forest pose pairs, built from those
  parts and its own data source, frozen layers and L2-SP anchor);
* ``forestvo/``: ``trainset`` (the data sources, the trainset builder, the split), ``config``,
  ``task`` (``ForestVOTask``, ``train``).

Evaluating a trained checkpoint is the runner's side (``forestbench/run/heldout.py``,
``forestbench/run/refine_eval.py``): nothing here imports ``forestbench.run``.

Every module holds at most one ``default_conf`` (a comment on every key); a trainer's config
nests them. The synthetic data the trainers draw from is the data layer's:
``loaders/homography.py`` (homography pairs of any image folder), ``loaders/augment.py``
(photometric augmentation), ``loaders/synthetic_matches.py`` (ForestVO's correspondences),
``loaders/pose_pairs.py`` (the refinement's synthetic forest pose pair sets, split by forest).
Every run writes the same files (listed in ``loop``).
"""
