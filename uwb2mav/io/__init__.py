"""Range sources (live, replay, CSV, plug-ins) and recording files."""
