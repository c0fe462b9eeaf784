"""Pictures of episodes: replays as PNG frames, GIFs and MP4s and whole-map
overviews (:mod:`coral.viz.replay`, ``coral render``)."""
