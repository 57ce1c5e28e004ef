"""The download stage: yt-dlp fetches (or local files verified) under one shared rate limiter.

- ``fetch``: one video per task (``fetch_video``), its record ``videos/<id>.json``, failure classes.
- ``limiter``: the budget every worker of a run shares (starts per window, concurrent slots, pauses).
"""
