"""Map point attribute indices shared by every reader (``SceneContext.point_types``).

A reader maps its own map vocabulary onto these indices; TRNet embeds them with
``nn.Embedding(num_point_types, d_model)``. Index 0 is the catch-all, so an unknown type is never
silently dropped: it is kept as ``OTHER``.
"""

OTHER = 0
LANE_CENTERLINE = 1  # HD-map lane centreline (AV2 lane_segments, ScenarioNet LANE_*)
LANE_BOUNDARY = 2  # painted lane boundary / road line (ROAD_LINE_*)
ROAD_EDGE = 3  # curb / road edge / drivable-area boundary
CROSSWALK = 4  # pedestrian crossing
ROAD_CENTERLINE = 5  # road-level navigation-map centreline (one per road, not per lane)
STOP_SIGN = 6
SPEED_BUMP = 7
DRIVEWAY = 8

NAMES = {
    OTHER: "other",
    LANE_CENTERLINE: "lane_centerline",
    LANE_BOUNDARY: "lane_boundary",
    ROAD_EDGE: "road_edge",
    CROSSWALK: "crosswalk",
    ROAD_CENTERLINE: "road_centerline",
    STOP_SIGN: "stop_sign",
    SPEED_BUMP: "speed_bump",
    DRIVEWAY: "driveway",
}
NUM_POINT_TYPES = len(NAMES)
