"""The CribsTV shots stage: cuts found with PySceneDetect, each shot measured, then kept or rejected.

- ``detect``: detection and per-shot measures (motion, zoom, sharpness) per video (``detect_video``).
- ``decide``: the keep/reject verdicts (thresholds and a manual rejects file), pure.
- ``contact``: contact sheets (HTML and PNG) for a person to review the verdicts.
"""
