"""kbr.eval.synth: rendered scenes with exact ground truth, for the demo, the tests and the benchmarks.

Modules (numpy, PyAV, Pillow and pyarrow only; nothing here imports the test suite):

- ``eval.synth.clips``: fixture videos with a frame-code strip (``texture``, ``render_video``, ``read_code``),
  edited tours (``Shot``, ``render_tour``) and the bundled demo clips (``write_demo``).
- ``eval.synth.room``: a textured room seen by a known pinhole camera, written in the frame stage's layout
  (``render_room``): ground truth for the COLMAP intrinsics stage.
- ``eval.synth.corridor``: a rendered corridor with exact depth (``Corridor``, ``render_depth``,
  ``render_corridor``, ``write_fixture``): the learning check's fixture and the training demo.
- ``eval.synth.planes``: planes with exact depth (``render_scene``): the evaluation demo's scene.

``python -m kbr.eval.synth clips OUT`` writes the demo clips and manifests,
``python -m kbr.eval.synth corridor OUT`` the corridor clip and its manifest (see ``eval.synth.__main__``).
"""
