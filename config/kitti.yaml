# depth_node on KITTI (raw drives or odometry sequences, e.g. bags written by kitti2mcap).
#   ros2 run ccnext_ros depth_node --ros-args --params-file config/kitti.yaml \
#       -p weights:=/path/to/ccnext_kitti.pt
# Without weights the sgbm backend runs (backend: auto).
# `/**/depth_node` applies in any namespace (`-r __ns:=/kitti`); a bare `depth_node:` would not.
/**/depth_node:
  ros__parameters:
    backend: auto
    weights: ""
    device: auto
    precision: fp32
    # The authors train and evaluate on KITTI at 1280x384 (aspect 3.33, KITTI 1242x375 is 3.31,
    # both multiples of 32); the windowed attention covers a fixed fraction of the width, so the
    # network sees KITTI at the scale it was trained on. On a CPU, 640x192 is about 4x faster
    # (same aspect) at the cost of half the disparity resolution.
    input_width: 1280
    input_height: 384
    # kitti2mcap stamps left (image_02) and right (image_03) from their own timestamp files, which
    # are not equal (the cameras are triggered together but stamped separately), so exact pairing
    # drops every frame. 0.03 s is below half the 0.1 s frame period (10 Hz), so a frame can never
    # pair with its neighbour's partner, and leaves room for the per-camera stamp skew.
    approximate_sync: true
    sync_slop: 0.03
    queue_size: 5
    # KITTI's evaluation range (ground truth is capped at 80 m).
    min_depth: 1.0
    max_depth: 80.0
    baseline: 0.0
    depth_encoding: 32FC1
    publish_colour_cloud: true
    point_stride: 2
    # auto: reliable for reliable publishers (kitti2mcap bags replay as reliable), else best effort.
    image_qos_reliability: auto
    image_qos_depth: 5
    status_period_s: 5.0
    # sgbm: KITTI disparities reach ~100 px at 4 m (fx 721 px, baseline 0.54 m).
    min_disparity: 0
    disparity_range: 128
    correlation_window_size: 5
