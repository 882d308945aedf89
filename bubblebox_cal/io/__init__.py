"""Camera files of the field in and out: calibmar `calibration.yaml`, mrcal `.cameramodel`, OpenCV FileStorage,
and `load_camera` / `save_camera` over them (`camera_files`)."""
