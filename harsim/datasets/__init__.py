"""Recipes to datasets: recipe files, jobs, per-clip draws, the clip synthesizer, Parquet datasets, generation, exports."""
