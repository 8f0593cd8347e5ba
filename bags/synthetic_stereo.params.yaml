# depth_node parameters for the synthetic sample bag (also read by `ccnext-bag process --params-file`);
# `/**` so it applies whatever namespace the node runs in.
# The scene reaches 2 m from the camera: 360.77 px * 0.54 m / 2 m = 97 px of disparity, more than
# sgbm's default range of 64, so the range is widened; a 9 px window suits 640x192 images.
/**:
  ros__parameters:
    backend: auto            # sgbm unless weights is set (no trained CCNeXt weights ship with the repo)
    disparity_range: 112
    correlation_window_size: 9
    min_depth: 0.5
    max_depth: 100.0
