"""Constants that cross module boundaries, defined once.

Units: clouds are ``(N, 3)`` float32 arrays in metres, world frame, unless a name says
otherwise.
"""

# Number of points DefGoalNet consumes and produces per cloud (paper Sec. IV).
CLOUD_SIZE = 512
# Number of points DeformerNet and the dense predictor consume per cloud.
SERVO_CLOUD_SIZE = 1024
# Points around the manipulation point flagged in DeformerNet's extra input channel.
MANIPULATION_POINT_NEIGHBOURS = 50

# Render labels (RgbdSensor label images). Values 0..N are Drake's reserved/empty range
# is handled by the cloud extractor; these are the per-object labels we assign.
LABEL_TISSUE = 10
LABEL_KIDNEY = 20
LABEL_ROBOT = 30
LABEL_CONTEXT_OTHER = 40
LABEL_HAND = 50
LABEL_CYLINDER = 60

# Zenoh key expressions: f"{KEY_PREFIX}/{task}/{service}".
KEY_PREFIX = "defgoal"
SERVICE_GOAL = "goal"
SERVICE_ACTION = "action"
SERVICE_GRASP_POINT = "grasp_point"
# The three services, in this order wherever they are listed.
SERVICES = (SERVICE_GOAL, SERVICE_ACTION, SERVICE_GRASP_POINT)

# The task names are in defgoal_sys.tasks.registry (TASK_NAMES).
# Robots a scenario can hold the tool with (scenario key ``robot``).
ROBOT_NAMES = ("psm", "baxter")

# Demonstration-dataset field names (see defgoal_sys/data/ for the on-disk format).
DEMO_INITIAL_CLOUD = "initial_object_cloud"
DEMO_CONTEXT_CLOUD = "context_cloud"
DEMO_FINAL_CLOUD = "final_object_cloud"
DEMO_WAYPOINT_CLOUDS = "waypoint_clouds"
DEMO_SUCCESS_PERCENTAGE = "success_percentage"
DEMO_SEED = "seed"
DEMO_SCENE_PARAMS = "scene_params"

# Training-batch keys (dicts of tensors), shared by nets, training and services.
BATCH_CURRENT = "current_cloud"
BATCH_CONTEXT = "context_cloud"
BATCH_GOAL = "goal_cloud"
BATCH_MANIPULATION_POINT = "manipulation_point"
BATCH_TRANSLATION = "translation"
BATCH_ROTATION = "rotation"
BATCH_GRASP_LABEL = "grasp_label"

# Held-out test configurations (paper: "100 unseen configurations"): seeds
# TEST_SEED_OFFSET .. TEST_SEED_OFFSET + TEST_SET_SIZE - 1, never used for training.
# Training seeds are 0, 1, 2, ... and must stay below TEST_SEED_OFFSET.
TEST_SEED_OFFSET = 1_000_000
TEST_SET_SIZE = 100
# Further demonstration-dataset field names (on-disk names, see docs/dataset.md).
DEMO_TASK = "task"
DEMO_SUCCESS = "success"
DEMO_EXTRAS = "extras"
DEMO_UNITS = "units"
# Key of the (S,) int64 demo seeds in the dict from DemoDataset.goal_training_arrays.
BATCH_SEEDS = "seeds"

# Liveliness tokens of running services: f"{KEY_PREFIX}/{LIVELINESS_CHUNK}/{task}/{service}".
# A chunk starting with "@" is verbatim in Zenoh: wildcard queries such as "defgoal/**" never
# match it, so service and liveliness key spaces stay apart.
LIVELINESS_CHUNK = "@live"

# Adam steps of the mean-goal baseline's fit (:class:`defgoal_sys.nets.baselines.MeanGoalBaseline`,
# cosine-decayed step; bench/mean_goal_fit.py measures the fit against its length).
MEAN_GOAL_ITERATIONS = 3000
