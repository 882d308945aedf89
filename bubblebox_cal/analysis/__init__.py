"""Analyses of a camera model: the caustic check (perspective or refractive?) and its plots."""
