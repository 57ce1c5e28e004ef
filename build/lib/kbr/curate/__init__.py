"""kbr.curate: rebuild the SlowTV and CribsTV training sets from URL manifests.

Heavy imports (yt-dlp, PyAV) live in the stage modules, so ``import curate.index`` stays cheap.
"""

__all__: list[str] = []
