"""Evaluating many episodes: batch evaluation on a pool or Ray (`evaluate`), summaries and tables
(`reporting`, `tables`, `table_writers`, `intervals`), the stress test (`scenarios`) and episode videos
(`video`: drawn by `video_frames`, captioned by `video_captions`)."""
