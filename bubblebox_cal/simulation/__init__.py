"""The virtual tank: rig descriptions and presets, physically based board rendering, pose generators, ground
truth, and simulated capture sessions in the layout real capture writes (docs/virtual-tank.md)."""
