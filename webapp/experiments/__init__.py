"""Reproductions of the paper's experiments in simulation (`sopra experiment …`)."""
