"""Outputs for tools without kinlog: the fused Arrow stream and diagnostics Parquet, the
Parquet export, MCAP (Foxglove), ROS 2 bag, TRC, C3D and BVH interchange in the lab frame
(``frames``), row selection at conversion (``select``), and the per-stream summaries
``inspect`` prints."""
