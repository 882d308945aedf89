"""Simulation: the virtual tank (rig descriptions and presets, physically based board rendering, pose
generators, board sessions with exact ground truth; docs/virtual-tank.md) and the bubble simulator (back-lit
ellipsoid bubbles, sequences with ground truth; docs/bubble-simulator.md). Both share the optics (`optics`:
thin-lens blur circle, kernels) and the session writer (`sessions.SimulatedSession`); the bubble renderer's ray
cache is the tile store of `bubblebox_cal.geometry.ray_cache` that the reconstruction uses."""
