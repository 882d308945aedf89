"""The box's pipeline: a validated bundle + a synchronized bubble sequence -> 3D bubble sizes, rise speeds and
gas flux (docs/reconstruction.md). Depends on the bundle loader, the geometry, numpy, scipy and OpenCV only."""
