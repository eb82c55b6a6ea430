# Camera -> base-frame calibration for osp (format: osp_ros/calibration.py).
# rotation: unit quaternion (w, x, y, z), camera -> base; translation: metres, camera -> base.
# Camera frames: x right, y down, z forward. camera_intrinsic/image_size are for tools only;
# the node takes intrinsics from CameraInfo.
base_frame: base_link
cameras:
  CAM_FRONT:
    frame_id: CAM_FRONT
    translation: [1.70079118954, 0.0159456324149, 1.51095763913]
    rotation: [0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755]
    camera_intrinsic: [[303.94012873117293, 0.0, 195.9040847387516], [0.0, 303.94012873117293, 117.96169579030742], [0.0, 0.0, 1.0]]
    image_size: [216, 384]
  CAM_FRONT_RIGHT:
    frame_id: CAM_FRONT_RIGHT
    translation: [1.5508477543, -0.493404796419, 1.49574800619]
    rotation: [0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485]
    camera_intrinsic: [[302.6033867041127, 0.0, 193.91237868613297], [0.0, 302.6033867041127, 118.88026244981012], [0.0, 0.0, 1.0]]
    image_size: [216, 384]
  CAM_FRONT_LEFT:
    frame_id: CAM_FRONT_LEFT
    translation: [1.52387798135, 0.494631336551, 1.50932822144]
    rotation: [0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068]
    camera_intrinsic: [[305.42350729436373, 0.0, 198.38771825649138], [0.0, 305.42350729436373, 115.14039692726861], [0.0, 0.0, 1.0]]
    image_size: [216, 384]
  CAM_BACK:
    frame_id: CAM_BACK
    translation: [0.0283260309358, 0.00345136761476, 1.57910346144]
    rotation: [0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578]
    camera_intrinsic: [[194.2130377362495, 0.0, 199.0127040782361], [0.0, 194.2130377362495, 115.62682172282996], [0.0, 0.0, 1.0]]
    image_size: [216, 384]
  CAM_BACK_LEFT:
    frame_id: CAM_BACK_LEFT
    translation: [1.03569100218, 0.484795032713, 1.59097014818]
    rotation: [0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753]
    camera_intrinsic: [[301.6179554902897, 0.0, 190.10701777823107], [0.0, 301.6179554902897, 118.26617916363254], [0.0, 0.0, 1.0]]
    image_size: [216, 384]
  CAM_BACK_RIGHT:
    frame_id: CAM_BACK_RIGHT
    translation: [1.0148780988, -0.480568219723, 1.56239545128]
    rotation: [0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798]
    camera_intrinsic: [[302.2832977403216, 0.0, 193.740697292127], [0.0, 302.2832977403216, 120.28699172379966], [0.0, 0.0, 1.0]]
    image_size: [216, 384]
