"""Named constants shared by the model, the agent and the harnesses (MatterSim / DUET conventions)."""
import math

NUM_VIEWS = 36
"""Discrete views per viewpoint: 3 elevation rows x 12 headings."""
VIEWS_PER_ROW = 12
"""Headings per elevation row (30 degree steps)."""
VIEW_STEP_RAD = math.radians(30.0)
"""Angle between neighbouring discrete views, horizontally and vertically."""
HORIZON_ROW = 1
"""Row 0 looks down (-30 deg), row 1 is the horizon, row 2 looks up (+30 deg)."""
SUCCESS_RADIUS_M = 3.0
"""R2R success radius in metres (strict ``<``)."""
MAX_DECISIONS = 15
"""Decision budget per episode (DUET's ``max_action_len``)."""
STOP_NODE_ID = 0
"""Prompt id of the stop action."""
IMAGE_PLACEHOLDER = "<image>"
"""Text marker of one node image in a prompt; the processor turns each into one image token."""
