"""Scene-level constants: one place for each (TASK_SPEC sections 1-4).

Everything geometric that both the scene builder and the task need lives here; the task's own
constants live in `tasks/config.py`. Values marked *(ours)* are CommNav choices where neither the
paper nor Habitat 3.0 fixes them.
"""

from __future__ import annotations

# --- versioning ---------------------------------------------------------------------------------
#: Bumped whenever generated houses change for the same seed (recorded in every meta.json).
GENERATOR_VERSION = "1"

# --- time (spec 1) -------------------------------------------------------------------------------
#: One environment step in seconds *(ours)*.
CONTROL_TIMESTEP = 0.1
#: Physics timestep written into every scene.xml; CONTROL_TIMESTEP must be a multiple of it.
PHYSICS_TIMESTEP = 0.02

# --- house geometry (spec 2) ----------------------------------------------------------------------
WALL_HEIGHT = 2.5
WALL_THICKNESS = 0.15
#: Clear doorway width: passes a 0.3 m-radius human and the robot (>= 0.9 m) *(ours)*.
DOOR_WIDTH = 1.0
#: Procedural footprint ranges in metres *(ours)*.
HOUSE_X_RANGE = (8.0, 16.0)
HOUSE_Y_RANGE = (6.0, 12.0)
ROOM_COUNT_RANGE = (4, 8)
#: Heights (m) at which a floorplan mesh is sliced to find the occupied footprint.
SLICE_HEIGHTS = (0.3, 0.9, 1.5)

# --- agents (spec 3-4) ---------------------------------------------------------------------------
ROBOT_RADIUS = 0.25
ROBOT_CAMERA_HEIGHT = 1.2
HUMAN_RADIUS = 0.3
HUMAN_HEIGHT = 1.7
#: Humanoid bodies attached to a standalone scene.xml (the task compiles its own count).
SCENE_HUMANS = 3

# --- navigation grid ------------------------------------------------------------------------------
#: Cell size of the occupancy / navigation grid in metres.
GRID_RESOLUTION = 0.05
#: Occupancy is inflated by this radius to get the navigation grid (the larger agent).
NAV_INFLATION_RADIUS = HUMAN_RADIUS
#: Start constraints (spec 2, Habitat).
MIN_ROBOT_TARGET_GEODESIC = 5.0
MIN_AGENT_SEPARATION = 1.0

# --- splits (spec 2) --------------------------------------------------------------------------------
DEFAULT_SPLIT_COUNTS = {"train": 32, "val": 4, "test": 12}
#: Disjoint seed ranges per split: seed of house i of split s is SPLIT_SEED_BASE[s] + base_seed * 1000 + i.
SPLIT_SEED_BASE = {"train": 0, "val": 500_000, "test": 1_000_000}

# --- MJCF geom groups (rays and renderers select by group) -----------------------------------------
GROUP_FLOOR = 0
GROUP_STRUCTURE = 1  # walls and furniture collision boxes (also what depth sensors see)
GROUP_VISUAL_MESH = 2  # the floorplan mesh, visual only (contype = conaffinity = 0)
GROUP_HUMAN = 3
GROUP_ROBOT = 4
