"""Orchestration on top of the library: the flows that train, fit, drive and report in one go —
named grids, the Dot sticker cache, the report's scene figures (example frames, route maps), the
video of an episode (``robustdrive render``).
Everything below (report, bench, training, attacks, models, sim) stays free of these flows."""
