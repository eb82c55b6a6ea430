# A five-camera car, an example rig (scripts/make_eval_rigs.py): 90 degree lenses at
# 800x450 every 72 degrees, 1.5 m high; CAM_FRONT_LEFT is pitched 20 degrees down.
# Camera -> base-frame calibration for osp (format: osp_ros/calibration.py).
# rotation: unit quaternion (w, x, y, z), camera -> base; translation: metres, camera -> base.
# Camera frames: x right, y down, z forward. camera_intrinsic/image_size are for tools only;
# the node takes intrinsics from CameraInfo.
base_frame: base_link
cameras:
  CAM_FRONT:
    frame_id: CAM_FRONT
    translation: [3.1, 0.0, 1.5]
    rotation: [0.5, -0.5, 0.5, -0.5]
    camera_intrinsic: [[400.00000000000006, 0.0, 400.0], [0.0, 400.00000000000006, 225.0], [0.0, 0.0, 1.0]]
    image_size: [450, 800]
  CAM_FRONT_LEFT:
    frame_id: CAM_FRONT_LEFT
    translation: [1.6489356881873896, 0.8559508646656382, 1.5]
    rotation: [0.5665147586240373, -0.8090669233189091, 0.12814361183495995, -0.08972712298025795]
    camera_intrinsic: [[400.00000000000006, 0.0, 400.0], [0.0, 400.00000000000006, 225.0], [0.0, 0.0, 1.0]]
    image_size: [450, 800]
  CAM_BACK_LEFT:
    frame_id: CAM_BACK_LEFT
    translation: [-0.6989356881873894, 0.5290067270632259, 1.5]
    rotation: [0.6300367553350505, -0.6300367553350505, -0.32101976096010304, 0.32101976096010304]
    camera_intrinsic: [[400.00000000000006, 0.0, 400.0], [0.0, 400.00000000000006, 225.0], [0.0, 0.0, 1.0]]
    image_size: [450, 800]
  CAM_BACK_RIGHT:
    frame_id: CAM_BACK_RIGHT
    translation: [-0.6989356881873894, -0.5290067270632259, 1.5]
    rotation: [0.32101976096010304, -0.32101976096010304, -0.6300367553350505, 0.6300367553350505]
    camera_intrinsic: [[400.00000000000006, 0.0, 400.0], [0.0, 400.00000000000006, 225.0], [0.0, 0.0, 1.0]]
    image_size: [450, 800]
  CAM_FRONT_RIGHT:
    frame_id: CAM_FRONT_RIGHT
    translation: [1.6489356881873896, -0.8559508646656382, 1.5]
    rotation: [0.11061587104123716, -0.11061587104123716, 0.6984011233337103, -0.6984011233337103]
    camera_intrinsic: [[400.00000000000006, 0.0, 400.0], [0.0, 400.00000000000006, 225.0], [0.0, 0.0, 1.0]]
    image_size: [450, 800]
