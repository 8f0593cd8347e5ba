"""Rectified stereo: geometry, calibration, pairing, classical matching, image buffers (no torch).

Holds: ``geometry`` (``CameraInfoData``, ``StereoCamera``, ``disparity_to_depth``, ``depth_to_points``, ...),
``calibration`` (KITTI calibration readers), ``rectify`` (``Rectifier`` for raw cameras), ``sync``
(``StereoSynchronizer``, ``StereoPair``), ``sgbm`` (``SgbmConfig``, ``SgbmMatcher``), ``confidence``
(left-right consistency, flip post-processing), ``image_encoding`` (sensor_msgs/Image and
CompressedImage buffers <-> numpy: ``decode_image``, ``encode_image``, ``to_rgb8``, ``decode_compressed``),
``image_header`` (a jpeg / png size from its header, the guard before decoding: ``compressed_size``),
``images`` (image files and resampling: ``read_rgb``, ``resize_rgb``, ``resize_rgb_sharp``). Depth
products: ``holes`` (``fill_holes``), ``temporal`` (``TemporalFilter``, ``warmup_frames``),
``uncertainty`` (``disparity_sigma``, ``depth_sigma``), ``voxel`` (``voxel_grid``), ``calibration_health``
(``check_calibration``), ``mask`` (``load_mask``, ``apply_mask``).

May import: ``ccnext_core.errors`` only. Importing a stereo module never imports torch.
"""
