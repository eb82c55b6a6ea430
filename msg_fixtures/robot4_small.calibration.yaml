# Camera -> base-frame calibration for osp (format: osp_ros/calibration.py).
# rotation: unit quaternion (w, x, y, z), camera -> base; translation: metres, camera -> base.
# Camera frames: x right, y down, z forward. camera_intrinsic/image_size are for tools only;
# the node takes intrinsics from CameraInfo.
base_frame: base_link
cameras:
  CAM_FRONT:
    frame_id: CAM_FRONT
    translation: [0.4, 0.0, 0.6]
    rotation: [0.454519477672044, -0.541675220419702, 0.541675220419702, -0.454519477672044]
    camera_intrinsic: [[92.376, 0.0, 160.0], [0.0, 92.376, 120.0], [0.0, 0.0, 1.0]]
    image_size: [240, 320]
  CAM_RIGHT:
    frame_id: CAM_RIGHT
    translation: [0.0, -0.15, 0.6]
    rotation: [0.0, 0.0, 0.766044443118978, -0.642787609686539]
    camera_intrinsic: [[92.376, 0.0, 160.0], [0.0, 92.376, 120.0], [0.0, 0.0, 1.0]]
    image_size: [240, 320]
  CAM_BACK:
    frame_id: CAM_BACK
    translation: [-0.4, 0.0, 0.6]
    rotation: [0.454519477672044, -0.541675220419702, -0.541675220419702, 0.454519477672044]
    camera_intrinsic: [[92.376, 0.0, 160.0], [0.0, 92.376, 120.0], [0.0, 0.0, 1.0]]
    image_size: [240, 320]
  CAM_LEFT:
    frame_id: CAM_LEFT
    translation: [0.0, 0.15, 0.6]
    rotation: [0.642787609686539, -0.766044443118978, 0.0, 0.0]
    camera_intrinsic: [[92.376, 0.0, 160.0], [0.0, 92.376, 120.0], [0.0, 0.0, 1.0]]
    image_size: [240, 320]
