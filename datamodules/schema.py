"""The batch schema: the one contract between data, model, rewards and metrics.

Every batch produced by :class:`coirl.datamodules.NuScenesDataModule` is a
``dict`` with the keys below (``B`` batch, ``V = 6`` camera views in
:data:`CAMERAS` order, ``H x W`` image size, ``n = 6`` future steps of 0.5 s,
``A`` agents padded per batch, ``P`` past frames of the temporal variant).

Frame: the current keyframe's LIDAR_TOP frame, x right, y forward, metres
(the VAD / ST-P3 evaluation protocol).  A box is ``(x, y, length, width, yaw)``; ``yaw`` is the
angle of the box's length axis from the +x axis, counter-clockwise, radians.
So a box heading straight ahead has ``yaw = pi / 2``.

=====================  ==========================  =========================================
key                    shape / dtype               meaning
=====================  ==========================  =========================================
img                    [B, V, 3, H, W] float32     frame T, normalised
img_prev               [B, V, 3, H, W] float32     frame T-3 (1.5 s earlier), world-model input
img_past               [B, P, V, 3, H, W] float32  frames T-1..T-P (only when P > 0)
img_prev_past          [B, P, V, 3, H, W] float32  frames T-4..T-3-P, the past of T-3 (only when P > 0)
lidar2img              [B, V, 4, 4] float32        lidar(T) -> pixel of the resized image
lidar2img_prev         [B, V, 4, 4] float32        lidar(T-3) -> pixel, for frame T-3
has_prev               [B] bool                    False at scene starts (T-3 := T)
ego_fut_trajs          [B, n, 2] float32           per-step displacements of the expert
ego_fut_masks          [B, n] float32              1 where the future step exists
fut_valid_flag         [B] bool                    all n steps exist
ego_fut_cmd            [B, 3] float32              one-hot [right, left, straight]
ego_his_trajs          [B, 2, 2] float32           two past per-step displacements, oldest first
ego_his_trajs_prev     [B, 2, 2] float32           T-3's two past displacements (its ego status)
ego_fut_trajs_prev     [B, n, 2] float32           expert displacements at T-3
ego_fut_masks_prev     [B, n] float32              1 where T-3's future step exists (its supervision)
ego_fut_cmd_prev       [B, 3] float32              command at T-3
agent_boxes            [B, A, 5] float32           agents at T
agent_fut_boxes        [B, A, n, 5] float32        agents at T+1..T+n (absolute, frame T)
agent_fut_masks        [B, A, n] float32           1 where the agent exists at that step
agent_valid            [B, A] bool                 False for padding
agent_cls              [B, A] int64                AGENT_VEHICLE, AGENT_HUMAN or AGENT_OTHER
agent_num_pts          [B, A] int64                lidar + radar points
agent_eval_mask        [B, A] bool                 agents the collision metric uses
drivable_bev           [B, 200, 200] bool          drivable area raster, see BEV_* below
agent_boxes_prev       [B, A', 5] float32          agents at T-3 (frame T-3), ``A'`` padded apart
agent_fut_boxes_prev   [B, A', n, 5] float32       agents at T-2..T-3+n (absolute, frame T-3)
agent_fut_masks_prev   [B, A', n] float32          1 where that agent exists at that step
agent_valid_prev       [B, A'] bool                False for padding
agent_cls_prev         [B, A'] int64               as agent_cls
drivable_bev_prev      [B, 200, 200] bool          drivable area around the ego at T-3 (frame T-3)
token, scene, location list[str] of length B       sample token, scene name, map location
=====================  ==========================  =========================================

The ``*_prev`` agent and map keys are what ``model.perception: privileged`` reads at frame T-3
(the world model's input); at a scene start they equal frame T's, like the other ``_prev`` keys.

BEV raster: cell (row, col) covers x in [col/2 - 50, (col+1)/2 - 50) and
y in [50 - (row+1)/2, 50 - row/2); i.e. ``col = floor(2x + 100)``,
``row = floor(100 - 2y)`` (the metric's occupancy convention).
"""

from __future__ import annotations

CAMERAS: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
N_FUTURE: int = 6
N_HISTORY: int = 2
PREV_OFFSET: int = 3  # keyframes between the world model's input and target (1.5 s at 2 Hz)

CMD_RIGHT, CMD_LEFT, CMD_STRAIGHT = 0, 1, 2
CMD_THRESHOLD_M: float = 2.0

AGENT_VEHICLE, AGENT_HUMAN, AGENT_OTHER = 0, 1, 2
EVAL_RANGE_X: float = 15.0
EVAL_RANGE_Y: float = 30.0

BEV_SIZE: int = 200
BEV_RES: float = 0.5
BEV_RANGE: float = 50.0

# The 10 nuScenes detection classes, by category name (the VAD / ST-P3 protocol:
# select by NAME, never by the row order of category.json).
DETECTION_CLASS: dict[str, str] = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.construction": "construction_vehicle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.trailer": "trailer",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.barrier": "barrier",
    "movable_object.trafficcone": "traffic_cone",
}
VEHICLE_DETECTION_CLASSES = frozenset(
    {"car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle"}
)
HUMAN_DETECTION_CLASSES = frozenset({"pedestrian"})


def agent_group(category_name: str) -> int:
    """Map a nuScenes category name to AGENT_VEHICLE, AGENT_HUMAN or AGENT_OTHER."""
    det = DETECTION_CLASS.get(category_name)
    if det in VEHICLE_DETECTION_CLASSES:
        return AGENT_VEHICLE
    if det in HUMAN_DETECTION_CLASSES:
        return AGENT_HUMAN
    return AGENT_OTHER


def command_from_future(last_x: float) -> int:
    """VAD's driving command from the lateral coordinate of the last future point."""
    if last_x >= CMD_THRESHOLD_M:
        return CMD_RIGHT
    if last_x <= -CMD_THRESHOLD_M:
        return CMD_LEFT
    return CMD_STRAIGHT
