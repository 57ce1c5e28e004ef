"""The optional intrinsics stage: per-video camera K from COLMAP (pycolmap) on windows of kept frames.

- ``windows``: which consecutive frames to reconstruct (motion score, spread over the video).
- ``plan``: the stage's parameters and the retry plan of COLMAP attempts, pure.
- ``camera``: COLMAP parameter vectors, rescaling, plausibility checks, pure.
- ``colmap``: the pycolmap adapter (the only module that imports pycolmap; versions 3.11 to 4.x).
- ``estimate``: runs the plan for one video (``estimate_video``) and stores its result.
"""
