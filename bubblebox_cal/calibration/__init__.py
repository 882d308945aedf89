"""From board views to a calibrated camera or rig: targets (`targets`), board detection (`board_detection`),
in-air intrinsics (`intrinsics`), pose starts (`initialization`), the one bundle adjustment over lenses,
housings, rig and boards (`adjustment`), the housing / stereo / correspondence workflows (`workflows`,
`correspondences`), cross-validation (`crossval`) and the output folder (`outputs`)."""
