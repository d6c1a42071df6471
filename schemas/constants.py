"""Named constants of the data contracts (DESIGN.md 4.2–4.4): landmarks, tokens, actions."""

from __future__ import annotations

from enum import IntEnum

# --- Aria hand landmarks (DESIGN.md 4.2): not MediaPipe's order. ---------------------------
NUM_HAND_LANDMARKS = 21
THUMB_TIP = 0
INDEX_TIP = 1
WRIST = 5
THUMB_MCP = 6  # the MCP-equivalent joint of the thumb
INDEX_MCP = 8
PALM_CENTER = 20
# The five retarget keypoints of appendix E.3, in this order.
RETARGET_KEYPOINTS = (WRIST, THUMB_MCP, THUMB_TIP, INDEX_MCP, INDEX_TIP)

HANDS = ("left", "right")  # index 0 = left, 1 = right, everywhere (hand-major)
LEFT, RIGHT = 0, 1


# --- Interaction-Centric Token (DESIGN.md 4.3, paper eq. ICT) --------------------------------
class EntityType(IntEnum):
    """Entity type code, the first float of a token."""

    PADDING = 0
    LEFT_HAND = 1
    RIGHT_HAND = 2
    ANCHOR_OBJECT = 3
    OTHER_OBJECT = 4


POSE9 = 9  # normalised translation (3) + 6D rotation (6)
POSE9_POS = slice(0, 3)  # within a pose-9 block (token or action): the translation ...
POSE9_ROT6D = slice(3, 9)  # ... then the 6D rotation's two columns
TOKEN_DIM = 1 + 3 * POSE9 + 1  # 29: [type | REF_T_E | E_T_LH | E_T_RH | g]
TOKEN_TYPE = slice(0, 1)
TOKEN_REF_T_E = slice(1, 10)
TOKEN_E_T_LH = slice(10, 19)
TOKEN_E_T_RH = slice(19, 28)
TOKEN_GRASP = slice(28, 29)
OBJECT_GRASP_SENTINEL = -1.0  # the grasp float of an object token
MAX_OBJECTS = 6
MAX_ENTITIES = 2 + MAX_OBJECTS  # hands first, then anchor, then other objects, then padding
HAND_ENTITIES = slice(LEFT, RIGHT + 1)  # the hand tokens' rows of the entity axis
ANCHOR_SLOT = 0  # observation.object_poses / object_mask: the anchor first (DESIGN.md 4.5)
# Token translations are divided by this length so that they are O(1) (metres / 0.5 m).
TOKEN_TRANSLATION_SCALE_M = 0.5

# --- Actions and auxiliary targets (DESIGN.md 4.4) -------------------------------------------
HAND_ACTION_DIM = 10  # position (3) + 6D rotation (6) + grasp (1), in REF
ACTION_DIM = 2 * HAND_ACTION_DIM  # left hand first, then right
ACTION_POS = (slice(0, 3), slice(10, 13))
ACTION_ROT = (slice(3, 9), slice(13, 19))
ACTION_GRASP = (9, 19)
CHUNK_SIZE = 50  # K, the prediction horizon (appendix I)
NUM_TRACE_KEYPOINTS = 3  # left gripper, right gripper, anchor object (normalised image coords)
TRACE_ANCHOR = 2  # the anchor object's keypoint, after the grippers (LEFT, RIGHT)

# --- Images ------------------------------------------------------------------------------------
POLICY_IMAGE_HEIGHT = 240
POLICY_IMAGE_WIDTH = 320
POLICY_FPS = 30

# --- Tasks -------------------------------------------------------------------------------------
DEFAULT_TASK = "serve_bread"  # what commands and flows run when no task is named (task_specs)
