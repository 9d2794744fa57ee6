"""Offscreen images, plots and frames (matplotlib Agg, imageio)."""
