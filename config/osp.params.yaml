# Parameters of the osp occupancy node, with their defaults (osp_ros/params.py is the
# reference: a test keeps this file equal to it). Use with
#   occupancy_node --ros-args --params-file config/osp.params.yaml
# "(ro)" = read-only: fixed at start-up. The others can change at run time
# (`ros2 param set /occupancy_node pois.mode boxes`); a bad value is rejected with the reason.
occupancy_node:
  ros__parameters:
    # -- inputs (ro) --
    cameras: [CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT]
    anchor_camera: CAM_FRONT                       # its frames open a set; the cloud has its stamp
    image_topic_pattern: "/{camera}/image_rect_compressed"
    info_topic_pattern: "/{camera}/camera_info"
    image_transport: compressed                    # compressed (CompressedImage) | raw (Image)
    qos:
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
    calibration_file: ""                           # "" = installed config/calibration_nuscenes.yaml
    base_frame: base_link                          # must be the calibration's base_frame
    model:
      checkpoint: ""                               # "" = the shipped model
      device: cpu                                  # cpu | cuda
      threads: 2
    # -- points of interest (runtime) --
    pois:
      mode: visible_grid                           # grid | visible_grid | boxes | points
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
    diagnostics:
      period: 1.0                                  # s (ro)
