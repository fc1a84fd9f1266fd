"""Scene-level constants: one place for each (docs/TASK.md §1-4).

Everything geometric that both the scene builder and the task need lives here; the task's own
constants live in `tasks/config.py`. Values marked *(ours)* are CommNav choices where neither the
paper nor Habitat 3.0 fixes them.
"""

from __future__ import annotations

# --- versioning ---------------------------------------------------------------------------------
#: Bumped whenever generated houses change for the same seed (recorded in every meta.json).
GENERATOR_VERSION = "1"
#: Bumped whenever imported houses change for the same file (recorded in their meta.json "source", so
#: houses imported by an older importer are rebuilt rather than skipped).
IMPORTER_VERSION = "4"  # 4: wide outer doors closed (MAX_OUTER_DOOR_WIDTH), no wall cavities as rooms

# --- time (docs/TASK.md §1) ----------------------------------------------------------------------
#: One environment step in seconds *(ours)*.
CONTROL_TIMESTEP = 0.1
#: Physics timestep written into every scene.xml; CONTROL_TIMESTEP must be a multiple of it.
PHYSICS_TIMESTEP = 0.02

# --- house geometry (docs/TASK.md §2.1) -----------------------------------------------------------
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
#: Horizontal faces from this height (m) up to the top slice are obstacles too (a table top between the
#: slices, a low bed below the first); lower ones (rugs, thresholds, the floor) are walked over.
SURFACE_MIN_HEIGHT = 0.1

# --- agents (docs/TASK.md §3-4) ------------------------------------------------------------------
ROBOT_RADIUS = 0.25
ROBOT_CAMERA_HEIGHT = 1.2
HUMAN_RADIUS = 0.3
HUMAN_HEIGHT = 1.7
#: Height of a human's eyes (sighting rays) and torso centre (robot visibility rays).
HUMAN_EYE_HEIGHT = 1.55
HUMAN_TORSO_HEIGHT = 1.0
#: Humanoid bodies attached to a standalone scene.xml (the task compiles its own count).
SCENE_HUMANS = 3

# --- navigation grid ------------------------------------------------------------------------------
#: Cell size of the occupancy / navigation grid in metres.
GRID_RESOLUTION = 0.05
#: Occupancy is inflated by this radius to get the navigation grid (the larger agent).
NAV_INFLATION_RADIUS = HUMAN_RADIUS
#: Start constraints (docs/TASK.md §2.4, Habitat).
MIN_ROBOT_TARGET_GEODESIC = 5.0
MIN_AGENT_SEPARATION = 1.0

# --- geodesic service (scenes/geodesic.py) ----------------------------------------------------------
#: A query point in an occupied cell at most this many cells from free space is snapped into it.
SNAP_DISTANCE_CELLS = 1.5
#: Path corners sit this far (cells) inside free space from the obstacle vertex they wrap around, and query
#: points closer than this to a blocked cell are moved out to it.
CORNER_INSET_CELLS = 1e-3

# --- where houses live ------------------------------------------------------------------------------
#: Environment variable naming the scene folder (`--scenes` / `--out` override it per command).
SCENES_ENV_VAR = "COMMNAV_SCENES"
#: Without it, houses live in the user's data folder, the same from every working directory:
#: $XDG_DATA_HOME/commnav/scenes, by default ~/.local/share/commnav/scenes (scenes.catalog).
USER_SCENES_SUBDIR = "commnav/scenes"

# --- splits (docs/TASK.md §2.3) ---------------------------------------------------------------------
DEFAULT_SPLIT_COUNTS = {"train": 32, "val": 4, "test": 12}
#: Disjoint seed ranges per split: seed of house i of split s is SPLIT_SEED_BASE[s] + base_seed * 1000 + i.
SPLIT_SEED_BASE = {"train": 0, "val": 500_000, "test": 1_000_000}

# --- MJCF names (docs/DESIGN.md "MJCF names"; the scene builder and the task find elements by these) --
ROBOT_BODY = "robot"
#: Planar joints: slide x, slide y, hinge yaw (joint values are world coordinates).
ROBOT_JOINTS = ("robot_x", "robot_y", "robot_yaw")
#: Velocity actuators on ROBOT_JOINTS, in the same order.
ROBOT_ACTUATORS = ("robot_vx", "robot_vy", "robot_wz")
ROBOT_CAMERA = "robot_camera"
#: Humanoid k is the body HUMAN_BODY_PREFIX + str(k) (`human_0`, `human_1`, ...); in the composer task
#: the PyMJCF attachment frame `human_k/` carries that role (see `tasks.entities.Humanoid`).
HUMAN_BODY_PREFIX = "human_"
#: Suffix of a humanoid's contact cylinder geom (`human_0_collider`).
HUMAN_COLLIDER_SUFFIX = "_collider"
#: Structure boxes are named `<kind>_<i>` with kind one of these (group GROUP_STRUCTURE).
STRUCTURE_KINDS = ("wall", "furniture", "door")  # door: a closed outer door (imports)
FLOOR_GEOM = "floor"


def human_body_name(index: int) -> str:
    """`human_{index}`: the MJCF body (or composer model) name of humanoid `index`."""
    return f"{HUMAN_BODY_PREFIX}{int(index)}"


# --- MJCF geom groups (rays and renderers select by group) -----------------------------------------
GROUP_FLOOR = 0
GROUP_STRUCTURE = 1  # walls and furniture collision boxes (also what depth sensors see)
GROUP_VISUAL_MESH = 2  # the floorplan mesh, visual only (contype = conaffinity = 0)
GROUP_HUMAN = 3
GROUP_ROBOT = 4

# --- procedural generator (docs/TASK.md §2.1, all *(ours)*) -----------------------------------------
#: Shortest side of a generated room, between wall centre lines (m).
ROOM_MIN_SIDE = 2.2
#: Width of the generated circulation strip (between wall centre lines): a corridor or an open hall.
CORRIDOR_WIDTH_RANGE = (1.2, 1.6)
OPEN_AREA_WIDTH_RANGE = (2.6, 3.4)
#: Probability that a generated house gets an open hall instead of a narrow corridor.
OPEN_AREA_PROB = 0.35
#: Doors keep at least this distance (m) between their jambs and the nearest wall junction.
DOOR_JAMB_MARGIN = 0.3
#: Furniture keeps out of a zone this deep (m) on both sides of every doorway.
DOOR_CLEARANCE = 1.0
#: Furniture pieces per generated house (inclusive range; fewer when they would block a room).
FURNITURE_COUNT_RANGE = (3, 7)
#: A room counts as reachable when at least this fraction of its floor is navigable and connected.
MIN_ROOM_NAVIGABLE_FRACTION = 0.25

# --- scene building (docs/TASK.md §2.1) --------------------------------------------------------------
#: Navigable space (m^2) below which a floorplan is rejected: too small for a 5 m robot-target start.
MIN_FREE_AREA = 8.0
#: Navigable pockets smaller than this (m^2), e.g. behind furniture, are dropped without a warning.
MIN_REGION_AREA = 0.5
#: Imported meshes are quantised to this grid (m; 2^-10, about 1 mm) before slicing, so the same
#: geometry in any format or unit gives the same mesh bit for bit. A binary step: a decimal
#: coordinate (metres, centimetres, millimetres, inches) can never sit exactly halfway.
MESH_QUANTUM = 2.0**-10
#: Openings up to this wide (m) are doorways between interior regions (they split rooms), and any
#: passage this narrow, through a wall of any thickness, is bridged when telling inside from outside
#: *(ours)*.
MAX_DOORWAY_WIDTH = 1.5
#: Gaps through the outer walls up to this wide (m) are doors: front, patio, sliding and garage doors
#: are closed for the robot (a collision box bounds the world) and the rooms behind them stay in the
#: house; wider ones leave the space behind them outdoors. `--max-door-width` overrides it
#: (docs/OWN_HOUSES.md) *(ours)*.
MAX_OUTER_DOOR_WIDTH = 3.2
#: The building's outline bridges wall gaps up to this wide (m, or the door width when larger): floor
#: inside it that an import leaves outdoors is reported *(ours)*.
OUTLINE_GAP_WIDTH = 6.0
#: An import that leaves more than this share of the floor inside the outline outdoors warns (fails
#: with --strict), naming the opening *(ours)*.
MAX_LOST_FLOOR_SHARE = 0.05
#: Chord angles over 180 degrees tried when bridging doorways (scenes/outline.py).
CHORD_DIRECTIONS = 16
#: Outdoor floor is "walled on most sides" (warned about: a room behind an opening wider than
#: OUTLINE_GAP_WIDTH?) when at least ENCLOSED_FRACTION of ENCLOSURE_RAYS rays from it meet structure
#: within ENCLOSURE_RANGE (m); sampled every ENCLOSURE_STEP (m).
ENCLOSED_FRACTION = 0.8
ENCLOSURE_RAYS = 32
ENCLOSURE_RANGE = 15.0
ENCLOSURE_STEP = 0.5
#: Deepest wall gap (m, the wall's thickness) still detected as a doorway on imports.
DOORWAY_DEPTH = 0.5
#: The same for doors in the outer walls (thick masonry, two skins with insulation) *(ours)*.
OUTER_WALL_DEPTH = 1.0
#: A doorway's chord meets the jambs within this angle (degrees) of square.
HEAD_ON_ANGLE = 30.0
#: Detected rooms on imports are regions of at least this area (m^2) once doorways are closed, and at
#: least this wide (m) somewhere: a person fits (a cavity inside a thick wall is no room).
MIN_ROOM_AREA = 1.0
MIN_ROOM_WIDTH = 2 * HUMAN_RADIUS
#: Depth (m) of the closed-door collision box put into an outer opening, from its outer face.
OUTER_DOOR_PLUG_DEPTH = 0.2
#: Agents placed at the spawn mount points keep this clearance (m) from any obstacle when possible.
SPAWN_CLEARANCE = 0.5

# --- robot actuation (docs/TASK.md §3) -----------------------------------------------------------------
#: A full linear command moves the robot this far per control step (Habitat 3.0: speed 10 at 120 Hz);
#: TaskConfig.max_linear_per_step defaults to it, and scene-level tools (bench) read it from here.
ROBOT_STEP_LENGTH = 1.0 / 12.0
#: ctrlrange of the velocity actuators robot_vx/vy (m/s) and robot_wz (rad/s); the task scales within it.
ROBOT_CTRL_LIMIT = 2.0
#: Velocity-servo gains (N s/m and N m s/rad): a time constant of ~0.05 s for the URDF's mass/inertia.
ROBOT_KV_LINEAR = 400.0
ROBOT_KV_YAW = 15.0

# --- MJCF collision bitmasks (contype / conaffinity) -------------------------------------------------
#: Floor and structure are static and share one bit; the robot and humans share another, so the robot
#: collides with walls, furniture and humans, never with the floor (it has no vertical DOF).
COLLISION_BIT_WORLD = 1
COLLISION_BIT_AGENT = 2
#: Furniture a generated house draws from: kind -> ((depth range), (length range), height) in metres.
#: Every height stays below max(SLICE_HEIGHTS) so the builder tells furniture from walls.
FURNITURE_KINDS = {
    "bed": ((1.4, 1.8), (1.9, 2.1), 0.55),
    "sofa": ((0.8, 0.95), (1.6, 2.2), 0.85),
    "table": ((0.8, 1.0), (1.0, 1.6), 0.75),
    "counter": ((0.6, 0.65), (1.4, 2.4), 0.95),
    "cabinet": ((0.45, 0.6), (0.8, 1.4), 1.2),
}
