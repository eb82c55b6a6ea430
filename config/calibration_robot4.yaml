# A four-camera robot, an example rig (osp world --rig, osp fixtures --rig): 120 degree lenses
# at 640x480 looking ahead, right, back and left, 0.6 m high, tilted 10 degrees down.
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
    camera_intrinsic: [[184.752, 0.0, 320.0], [0.0, 184.752, 240.0], [0.0, 0.0, 1.0]]
    image_size: [480, 640]
  CAM_RIGHT:
    frame_id: CAM_RIGHT
    translation: [0.0, -0.15, 0.6]
    rotation: [0.0, 0.0, 0.766044443118978, -0.642787609686539]
    camera_intrinsic: [[184.752, 0.0, 320.0], [0.0, 184.752, 240.0], [0.0, 0.0, 1.0]]
    image_size: [480, 640]
  CAM_BACK:
    frame_id: CAM_BACK
    translation: [-0.4, 0.0, 0.6]
    rotation: [0.454519477672044, -0.541675220419702, -0.541675220419702, 0.454519477672044]
    camera_intrinsic: [[184.752, 0.0, 320.0], [0.0, 184.752, 240.0], [0.0, 0.0, 1.0]]
    image_size: [480, 640]
  CAM_LEFT:
    frame_id: CAM_LEFT
    translation: [0.0, 0.15, 0.6]
    rotation: [0.642787609686539, -0.766044443118978, 0.0, 0.0]
    camera_intrinsic: [[184.752, 0.0, 320.0], [0.0, 184.752, 240.0], [0.0, 0.0, 1.0]]
    image_size: [480, 640]
