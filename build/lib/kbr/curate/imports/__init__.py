"""``kbr curate import``: datasets that come as image folders (KITTI raw, the Mannequin Challenge) indexed for training.

``common.py`` holds what every importer shares (the input errors, split files, the image check and optional
JPEG transcode, the index writer under the run lock); ``kitti.py`` and ``mannequin.py`` read their layouts.
"""
