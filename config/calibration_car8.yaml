# An eight-camera car, an example rig (scripts/make_eval_rigs.py): 70 degree lenses at
# 640x360 every 45 degrees, 1.7 m high, level.
# Camera -> base-frame calibration for osp (format: osp_ros/calibration.py).
# rotation: unit quaternion (w, x, y, z), camera -> base; translation: metres, camera -> base.
# Camera frames: x right, y down, z forward. camera_intrinsic/image_size are for tools only;
# the node takes intrinsics from CameraInfo.
base_frame: base_link
cameras:
  CAM_FRONT:
    frame_id: CAM_FRONT
    translation: [3.2, 0.0, 1.7]
    rotation: [0.5, -0.5, 0.5, -0.5]
    camera_intrinsic: [[457.0073621574767, 0.0, 320.0], [0.0, 457.0073621574767, 180.0], [0.0, 0.0, 1.0]]
    image_size: [360, 640]
  CAM_FRONT_LEFT:
    frame_id: CAM_FRONT_LEFT
    translation: [2.555634918610405, 0.67175144212722, 1.7]
    rotation: [0.6532814824381883, -0.6532814824381882, 0.2705980500730985, -0.2705980500730985]
    camera_intrinsic: [[457.0073621574767, 0.0, 320.0], [0.0, 457.0073621574767, 180.0], [0.0, 0.0, 1.0]]
    image_size: [360, 640]
  CAM_LEFT:
    frame_id: CAM_LEFT
    translation: [1.0000000000000002, 0.95, 1.7]
    rotation: [0.7071067811865476, -0.7071067811865475, 2.1648901405887332e-17, -2.1648901405887332e-17]
    camera_intrinsic: [[457.0073621574767, 0.0, 320.0], [0.0, 457.0073621574767, 180.0], [0.0, 0.0, 1.0]]
    image_size: [360, 640]
  CAM_BACK_LEFT:
    frame_id: CAM_BACK_LEFT
    translation: [-0.5556349186104046, 0.6717514421272202, 1.7]
    rotation: [0.6532814824381883, -0.6532814824381882, -0.27059805007309845, 0.27059805007309845]
    camera_intrinsic: [[457.0073621574767, 0.0, 320.0], [0.0, 457.0073621574767, 180.0], [0.0, 0.0, 1.0]]
    image_size: [360, 640]
  CAM_BACK:
    frame_id: CAM_BACK
    translation: [-1.2000000000000002, 1.1634144591899854e-16, 1.7]
    rotation: [0.5, -0.5000000000000001, -0.5, 0.5]
    camera_intrinsic: [[457.0073621574767, 0.0, 320.0], [0.0, 457.0073621574767, 180.0], [0.0, 0.0, 1.0]]
    image_size: [360, 640]
  CAM_BACK_RIGHT:
    frame_id: CAM_BACK_RIGHT
    translation: [-0.555634918610405, -0.67175144212722, 1.7]
    rotation: [0.27059805007309856, -0.27059805007309856, -0.6532814824381883, 0.6532814824381882]
    camera_intrinsic: [[457.0073621574767, 0.0, 320.0], [0.0, 457.0073621574767, 180.0], [0.0, 0.0, 1.0]]
    image_size: [360, 640]
  CAM_RIGHT:
    frame_id: CAM_RIGHT
    translation: [0.9999999999999996, -0.95, 1.7]
    rotation: [6.494670421766199e-17, -6.494670421766199e-17, -0.7071067811865476, 0.7071067811865475]
    camera_intrinsic: [[457.0073621574767, 0.0, 320.0], [0.0, 457.0073621574767, 180.0], [0.0, 0.0, 1.0]]
    image_size: [360, 640]
  CAM_FRONT_RIGHT:
    frame_id: CAM_FRONT_RIGHT
    translation: [2.555634918610404, -0.6717514421272203, 1.7]
    rotation: [0.2705980500730984, -0.2705980500730984, 0.6532814824381883, -0.6532814824381883]
    camera_intrinsic: [[457.0073621574767, 0.0, 320.0], [0.0, 457.0073621574767, 180.0], [0.0, 0.0, 1.0]]
    image_size: [360, 640]
