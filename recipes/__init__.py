"""The pipelines that build the bundled checkpoints under ``models/``, one module per step,
each run as ``python -m recipes.<name>`` from the repository root.

Measuring code lives in ``benchmarks/``: a benchmark may import a recipe (to train what it
measures), a recipe never imports a benchmark. A setting that a benchmark chose by
measurement is written down here as a constant, next to the page that measured it.

One Makefile target per bundled model rebuilds it from scratch:

- ``make toy-model`` → ``models/toy-multimodal``: ``toy``.
- ``make model-geco-metaworld-mt10`` → ``models/geco-metaworld-mt10``: ``metaworld_mt10``
  (demonstrations, the 20,000-step field, its unknown-prompt row by ``unknown_prompt``, the
  warm-start fine-tune, the served sampler and warm-start defaults), then the OOD calibration
  (``episode_calibration``).
- ``make model-geco-metaworld-mt10-camera`` → ``models/geco-metaworld-mt10-camera``:
  ``python -m benchmarks.metaworld.camera`` trains and evaluates the camera policy, then
  ``camera_bundle`` writes the bundle (weights, config, card) from that run's
  ``results.json``.

Shared parts: ``lanes`` (several models trained side by side, one process per core),
``metaworld_profiles`` (the full and quick sizes of the Meta-World runs), ``warm_defaults``
(a warm-start design measured by ``benchmarks.metaworld.warm``, written into a checkpoint).
"""
