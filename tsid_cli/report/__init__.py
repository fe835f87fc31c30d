"""Reports: figures and tables for people (PNG via matplotlib Agg)."""
