"""What the box needs to turn pixels into metres: poses, lens models, housings, cameras, rigs, water, rays.

Everything here is SI (metres, radians) and every pose names its frames (`a_from_b`). Depends on numpy, scipy
and `bubblebox_core` only; never on calibration, io, simulation or reconstruction.
"""
