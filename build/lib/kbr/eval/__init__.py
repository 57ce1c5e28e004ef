"""kbr.eval: zero-shot evaluation of monocular depth models.

Modules (each keeps its heavy imports inside its functions, so ``import eval.metrics`` needs numpy only):

- ``eval.targets``: the targets NPZ contract (``depth``, ``K``, optional ``edge``/``images``/``shape``), I/O.
- ``eval.geometry``: intrinsics helpers, back-projection, evaluation crops.
- ``eval.align``: least-squares (disparity space) and median alignment.
- ``eval.metrics``: image-based and point-cloud metrics (scipy KD-tree).
- ``eval.score``: resize -> mask -> align -> clip -> metrics, per image and averaged.
- ``eval.predict``: model loaders (a registry; TorchScript today) and prediction export.
- ``eval.runner``: predict and score as library calls (``run_predict``, ``run_score``), behind ``eval.cli``.
- ``eval.table``: multi-model tables (Markdown, LaTeX, CSV, bar plot).
- ``eval.datasets``: converters from each benchmark's official layout to a targets NPZ.
- ``eval.demo``: a self-contained demo with exact synthetic depth.
- ``eval.synth``: rendered scenes with exact ground truth (clips, room, corridor, planes) for the demo, the tests
  and the benchmarks; ``python -m kbr.eval.synth`` writes the demo's inputs.
- ``eval.cli``: ``kbr eval`` (typer).
"""
