"""SMPL-X skeleton definitions shared by the trainer and the player (numpy only).

Joint order is SMPL-X's: 55 kinematic joints, then the 21 vertex-picked extra joints,
then 51 face landmarks and 17 face-contour landmarks (144 outputs with the contour).
"""
import numpy as np

SMPLX_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "jaw", "left_eye", "right_eye",
    "left_index1", "left_index2", "left_index3", "left_middle1", "left_middle2", "left_middle3",
    "left_pinky1", "left_pinky2", "left_pinky3", "left_ring1", "left_ring2", "left_ring3",
    "left_thumb1", "left_thumb2", "left_thumb3",
    "right_index1", "right_index2", "right_index3", "right_middle1", "right_middle2", "right_middle3",
    "right_pinky1", "right_pinky2", "right_pinky3", "right_ring1", "right_ring2", "right_ring3",
    "right_thumb1", "right_thumb2", "right_thumb3",
)
NUM_JOINTS = len(SMPLX_JOINT_NAMES)  # 55

SMPLX_PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
     20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
     21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53],
    dtype=np.int64,
)

# Extra joints taken straight from mesh vertices, in SMPL-X's output order (indices 55..75).
# The ids are SMPL-X's; the free body orders its vertices so the same ids land on the same anatomy.
SMPLX_EXTRA_JOINTS = (
    ("nose", 9120), ("right_eye_tip", 9929), ("left_eye_tip", 9448), ("right_ear", 616), ("left_ear", 6),
    ("left_big_toe", 5770), ("left_small_toe", 5780), ("left_heel", 8846),
    ("right_big_toe", 8463), ("right_small_toe", 8474), ("right_heel", 8635),
    ("left_thumb_tip", 5361), ("left_index_tip", 4933), ("left_middle_tip", 5058),
    ("left_ring_tip", 5169), ("left_pinky_tip", 5286),
    ("right_thumb_tip", 8079), ("right_index_tip", 7669), ("right_middle_tip", 7794),
    ("right_ring_tip", 7905), ("right_pinky_tip", 8022),
)
EXTRA_JOINT_VERTEX_IDS = np.array([v for _, v in SMPLX_EXTRA_JOINTS], dtype=np.int64)
NUM_LANDMARKS = 51
NUM_CONTOUR = 17
LANDMARK_START = NUM_JOINTS + len(SMPLX_EXTRA_JOINTS)  # 76
NUM_OUTPUTS = LANDMARK_START + NUM_LANDMARKS + NUM_CONTOUR  # 144

# OpenPose layouts (ControlNet v1.1 openpose), as indices into the 144 SMPL-X outputs (the smplx package's OpenPose joint mapping, as ControlNet's openpose annotator draws it).
OPENPOSE_BODY18 = np.array([55, 12, 17, 19, 21, 16, 18, 20, 2, 5, 8, 1, 4, 7, 56, 57, 58, 59], dtype=np.int64)
OPENPOSE_LEFT_HAND21 = np.array(
    [20, 37, 38, 39, 66, 25, 26, 27, 67, 28, 29, 30, 68, 34, 35, 36, 69, 31, 32, 33, 70], dtype=np.int64)
OPENPOSE_RIGHT_HAND21 = np.array(
    [21, 52, 53, 54, 71, 40, 41, 42, 72, 43, 44, 45, 73, 49, 50, 51, 74, 46, 47, 48, 75], dtype=np.int64)
OPENPOSE_FACE68 = np.arange(LANDMARK_START, NUM_OUTPUTS, dtype=np.int64)
# OpenPose face-68 order puts the 17 contour points first, then SMPL-X's 51 landmarks.
OPENPOSE_FACE68 = np.concatenate([OPENPOSE_FACE68[NUM_LANDMARKS:], OPENPOSE_FACE68[:NUM_LANDMARKS]])

# Which body-18 points count as face points for occlusion culling (nose, eyes, ears).
OPENPOSE_BODY18_FACE_POINTS = np.array([0, 14, 15, 16, 17], dtype=np.int64)

# Body pose (63 = 21 joints x 3, axis-angle) indexes joints 1..21; these are body_pose joint slots.
BODY_POSE_LEFT_SHOULDER = SMPLX_JOINT_NAMES.index("left_shoulder") - 1  # 15
BODY_POSE_RIGHT_SHOULDER = SMPLX_JOINT_NAMES.index("right_shoulder") - 1  # 16
BODY_POSE_LEFT_HIP = SMPLX_JOINT_NAMES.index("left_hip") - 1  # 0
BODY_POSE_RIGHT_HIP = SMPLX_JOINT_NAMES.index("right_hip") - 1  # 1
