"""Rerun entity paths and MCAP topic names, in one place so viewers and tests agree."""

# rerun timelines: the frame index, and the frames' own integer-nanosecond times
TIMELINE_FRAME = "frame"
TIMELINE_VIDEO = "video_time"

# rerun entities
ENTITY_WORLD = "world"
ENTITY_CAMERA = "world/camera"  # pinhole + rectified left image + person boxes
ENTITY_IMAGE = "world/camera/image"
# the people's boxes, and their labels shown from 2D points (a box's label wraps to its width)
ENTITY_BOXES = "world/camera/image/people"
# depth is logged at reduced resolution, under its own pinhole at the same pose as ENTITY_CAMERA
# (not under it: the camera's 2D view shows the image alone)
ENTITY_DEPTH_CAMERA = "world/depth_camera"
ENTITY_DEPTH_IMAGE = "world/depth_camera/depth"
ENTITY_PEOPLE_3D = "world/people"
ENTITY_DISTANCE = "distance"  # distance/slot_<k>: a person's smoothed distance and raw observation
ENTITY_CLOSING = "closing_speed"  # closing_speed/slot_<k>: m/s along the line of sight, + approaching
ENTITY_TTC = "ttc"  # ttc/slot_<k>: time to collision (s), while approaching and under TTC_PLOT_MAX_S
ENTITY_SYNC = "sync/residual_ms"
ENTITY_TIMING = "timing"  # the stage times (ms): one series (instance) per stage
ENTITY_LATENCY = "latency/age_ms"  # live input: age of the pair when its result was emitted
ENTITY_ALERTS = "alerts"  # TextLog: one entry per alert raised or cleared
ENTITY_ALERT_BOXES = "world/camera/image/alerts"  # the boxes of the people in alert, highlighted
ENTITY_ALERT_POINTS = "world/alerts"  # their 3D points, highlighted
ENTITY_ALERT_THRESHOLD = "distance/alert_threshold"  # the alert distance, a line in the distance plot

# MCAP topics (Foxglove schemas, JSON encoding)
TOPIC_IMAGE = "/camera/left/image"
TOPIC_CALIBRATION = "/camera/left/calibration"
TOPIC_ANNOTATIONS = "/camera/left/annotations"
TOPIC_SCENE = "/scene/people"
TOPIC_TRACKS = "/tracks"
TOPIC_ALERT_LOG = "/alerts"  # foxglove.Log, so Foxglove's Log panel lists them
TOPIC_ALERT_EVENTS = "/alerts/events"  # the JSONL event record
