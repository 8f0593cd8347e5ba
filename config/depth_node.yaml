# depth_node defaults (the same values the node declares; test_params checks they agree).
#   ros2 run ccnext_ros depth_node --ros-args --params-file config/depth_node.yaml
# Topics (remap with -r): left/image_rect, right/image_rect in (camera_info beside each resolved
# image topic unless left/camera_info, right/camera_info are remapped); depth, depth/camera_info,
# disparity, points2 out.
# `/**/depth_node` applies in any namespace (`-r __ns:=/kitti`); a bare `depth_node:` would not.
/**/depth_node:
  ros__parameters:
    # Backend: auto runs ccnext when weights is set (a project checkpoint or the directory of the
    # authors' release files), else the classical sgbm.
    backend: auto
    weights: ""
    device: auto            # cpu | cuda | auto
    precision: auto         # auto (fused bf16 where bf16 is native, else fused fp32; cuda fp16) | fp32 | bf16 | fp16
    runtime: torch          # torch | onnxruntime | openvino | auto (fastest installed, timed once, cached)
    backend_process: auto   # auto (child in depth_lifecycle_node, inline in depth_node) | child | inline
    input_width: 640        # network input size, multiples of 32
    input_height: 192
    num_threads: 0          # 0: library default
    max_batch: 1            # several rigs with ccnext: pairs per forward (1: the rigs take turns; 0: no cap)
    # Pairing: exact stamps by default.
    approximate_sync: false
    sync_slop: 0.02         # seconds
    queue_size: 5
    # Depth: NaN (32FC1) / 0 (16UC1) outside [min_depth, max_depth] metres.
    min_depth: 0.1
    max_depth: 100.0
    baseline: 0.0           # metres; 0 = from the camera_info P matrices
    depth_encoding: 32FC1   # 32FC1 metres | 16UC1 millimetres
    publish_colour_cloud: true
    point_stride: 1
    # Confidence (topic `confidence`, 32FC1 in [0, 1]); min_confidence 0 = off.
    confidence_method: lr_check   # lr_check | none
    min_confidence: 0.0
    post_process: false     # ccnext only: flip post-processing (a second network pass)
    # Depth filters (docs/DEPTH_NODE.md, "Depth filters and uncertainty"); 0 = off.
    fill_holes_max_px: 0          # px; filled pixels get confidence <= 0.5
    temporal_alpha: 0.0           # weight of the new frame, (0, 1]
    temporal_delta: 0.25          # px; larger changes are taken at once
    temporal_hold_frames: 0       # frames an invalid pixel keeps its last value
    # Inputs: rectify raw images in the node (from K, D, R, P); size guard, checked before decoding.
    rectify: false
    max_image_pixels: 16777216   # 4096 x 4096
    # Input QoS: auto takes what the publishers offer (reliable when all of them are reliable,
    # else best effort); qos_overrides./<topic>.subscription.reliability|depth|history win.
    image_qos_reliability: auto   # auto | best_effort | reliable
    image_qos_depth: 5
    image_transport: raw          # raw | compressed (<image topic>/compressed, jpeg/png)
    status_period_s: 5.0    # 0 = no status line
    warning_throttle_s: 5.0
    # sgbm, stereo_image_proc names and defaults.
    min_disparity: 0
    disparity_range: 64
    correlation_window_size: 15
    uniqueness_ratio: 15.0
    speckle_size: 100
    speckle_range: 4
    disp12_max_diff: 0
    P1: 200.0
    P2: 400.0
    full_dp: false
    prefilter_cap: 31
    # Clouds, calibration health, robot mask.
    points_voxel_size: 0.0        # metres; > 0: points2 is a voxel-grid cloud (one centroid per voxel)
    points_period_s: 0.0          # least seconds between clouds by stamp; 0 = every pair
    calibration_check_period_s: 10.0   # 0 = check each new calibration only
    mask_image: ""                # PNG of the left image's size; zero pixels get no depth
