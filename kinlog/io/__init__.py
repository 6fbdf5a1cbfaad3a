"""Outputs for tools without kinlog: the fused Arrow stream and diagnostics Parquet, the
Parquet export, MCAP, TRC and C3D interchange, and the per-stream summaries ``inspect``
prints."""
