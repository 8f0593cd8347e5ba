# depth_node serving three stereo rigs in one process with one backend (docs/DEPTH_NODE.md, "Several cameras").
#   ros2 launch ccnext_ros multi_rig.launch.py            (or: ros2 run ccnext_ros depth_node --ros-args
#                                                           --params-file config/multi_rig.yaml)
# Each rig reads <rig>/left/image_rect, <rig>/right/image_rect (+ camera_info beside them) and publishes
# <rig>/depth, <rig>/depth/camera_info, <rig>/disparity, <rig>/points2, ... in that rig's left frame.
# A nested block under a rig's name overrides a per-camera parameter for that rig only; the shared
# model's parameters (backend, weights, device, precision, runtime, input_width, input_height,
# backend_process, num_threads, max_batch) and status_period_s, warning_throttle_s are node-wide: set per rig,
# the node refuses to start, naming it.
/**/depth_node:
  ros__parameters:
    rigs: [front, rear, left]
    backend: auto           # ccnext when weights is set (one network for all rigs), else sgbm
    weights: ""
    max_batch: 1            # ccnext: one pair per forward, the rigs in turn (a batch of 3 costs memory, no speed)
    max_depth: 20.0         # every rig but front
    front:
      max_depth: 40.0       # the forward rig looks farther
    rear:
      depth_encoding: 16UC1 # millimetres for a consumer that wants uint16
    left:
      image_transport: compressed   # reads left/left/image_rect/compressed
