# Parameters of the osp occupancy node, with their defaults (osp_ros/params.py is the
# reference: a test keeps this file equal to it). Use with
#   occupancy_node --ros-args --params-file config/osp.params.yaml
# "/**:" applies to the node whatever its name and namespace (a launch file's namespace too).
# "(ro)" = read-only: fixed at start-up. The others can change at run time
# (`ros2 param set /occupancy_node pois.mode boxes`); a bad value is rejected with the reason.
# Inputs are the private topics ~/input/<camera>/image[/compressed] and ~/input/<camera>/camera_info:
# remap them (README: topics and remaps). QoS per topic: qos_overrides.<topic>.subscription.reliability
# and .depth, e.g. (the topic as resolved, after remapping):
#   qos_overrides:
#     /CAM_FRONT/image_rect_compressed:
#       subscription: {reliability: reliable, depth: 10}
/**:
  ros__parameters:
    # -- inputs (ro) --
    cameras: [CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT]
    autoware:                                      # inputs:=autoware: /sensing/camera/<cameraN> of each camera,
      cameras: [camera0, camera1, camera2, camera3, camera4, camera5]   # in `cameras` order (explicit: it matters)
    anchor_camera: CAM_FRONT                       # its frames open a set; the cloud has its stamp
    image_transport: compressed                    # compressed (CompressedImage) | raw (Image)
    images_rectified: true                         # true: project with P; false: K, undistort with D
    qos:                                           # deprecated: the default of every qos_overrides
      reliability: best_effort                     # best_effort (SensorDataQoS) | reliable
      depth: 5
    # -- synchronisation (ro, except stale_timeout) --
    sync:
      max_time_diff: 0.06                          # s, camera stamp vs anchor stamp
      max_time_before: 0.01                        # s a camera may fire before the anchor
      wait: 0.0                                    # s of extra stream time for a late camera
      reset_threshold: 1.0                         # s, stamp jump back that resets (bag loop)
      min_cameras: 1                               # degraded mode floor; = number of cameras: off
    stale_timeout: 1.0                             # s without images: camera stale, WARN, not used
    # -- calibration and model (ro) --
    extrinsics_source: auto                        # tf (/tf_static) | yaml (calibration_file) | auto
    extrinsics_wait: 2.0                           # s auto waits for /tf_static before your calibration_file
    calibration_file: ""                           # "": auto waits for /tf_static; yaml: the shipped nuScenes file
    base_frame: base_link                          # the calibration's base_frame / the TF target frame
    output_frame: ""                               # "" = base_frame; else the cloud is moved there through TF
    # -- ego motion (ro): each camera moved to the anchor image's stamp --
    ego_motion:
      source: auto                                 # auto (tf, else odometry, else none) | tf | odometry | none
      odom_frame: odom                             # /tf lookups: odom_frame -> base_frame at each stamp
      max_extrapolation: 0.1                       # s past a source's newest sample: beyond, it is stale
      wait: 0.05                                   # s (node clock) a set waits for motion to reach its last image
    model:
      checkpoint: ""                               # "" = the shipped model for the rig
      device: cpu                                  # cpu | cuda
      threads: 2
      backbone_runtime: auto                       # auto (bf16 where native, else channels_last) | fp32 | channels_last | bf16
      plan_max_points: 131072                      # observed PoIs up to this many keep camera-free decoder work (~0.9 kB each); 0 = off
      runtime: torch                               # torch | onnxruntime | openvino (these two run model.onnx)
      onnx: ""                                     # `osp export-onnx` directory for onnxruntime / openvino
    # -- points of interest (runtime) --
    pois:
      mode: visible_grid                           # grid | visible_grid | boxes | points | path (~/input/path)
      range: [-40.2, -40.2, -1.2, 39.8, 39.8, 5.2] # m, base_frame; whole voxels per axis; this
                                                   # 0.8 m grid hits every other Occ3D voxel centre
      voxel_size: 0.8                              # m
      boxes: [-10.0, -10.0, -1.0, 10.0, 10.0, 2.2] # 6 numbers per box (mode boxes)
      points: [10.0, 0.0, 0.0]                     # 3 numbers per point (mode points)
      max_points: 200000                           # larger PoI settings are rejected
    # -- output (runtime) --
    confidence_threshold: 0.0                      # gated inference: 0 = off, (0, 1] (paper 0.9)
    publish_free: false
    min_confidence: 0.0
    cache_frames: 3                                # encoded frames kept for ~/query_points
    service:
      max_points: 100000
      stamp_tolerance: 0.5                         # s between a query stamp and a cached frame
      lazy_wait: 2.0                               # s a zero-stamp query waits after a lazy idle for a new frame
    path:                                          # corridors along a nav_msgs/Path: pois.mode path, ~/query_path
      half_width: 1.2                              # m either side of the path (a request's 0)
      z_min: 0.2                                   # m in base_frame, above a ground at z 0
      z_max: 2.2
      max_length: 60.0                             # m along the path
      voxels: [0.2, 10.0, 0.4, 30.0, 0.8]          # voxel, up to m, ..., voxel beyond
      footprint: [0.0, 0.0, 0.0, 0.0]              # the vehicle's outline [x_min, y_min, x_max, y_max], m; 0s: none
      max_age: 2.0                                 # s (pois.mode path) a path is used after its stamp; 0 = always
      min_confidence: 0.5                          # an occupied point this confident blocks
      max_points: 200000                           # corridor points per request
      max_poses: 10000
    lazy: false                                    # no inference without a cloud subscriber or query
    lazy_timeout: 5.0                              # s after a query that lazy mode keeps inferring
    diagnostics:
      period: 1.0                                  # s (ro)
      max_processing_time: 1.0                     # s per frame before WARN; 0 = no budget
