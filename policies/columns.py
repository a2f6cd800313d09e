"""Column names of the state and action vectors (paper §V-C) and of demonstration CSVs."""

from __future__ import annotations

STATE_COLUMNS: tuple[str, ...] = (
    "x_a", "y_a", "z_a", "h_a", "l_a", "w_a", "cos_theta", "sin_theta", "h_b", "w_b", "h_c", "w_c",
)
ACTION_COLUMNS: tuple[str, ...] = (
    "p_x", "p_y", "p_z",
    "d1_x", "d1_y", "d1_z", "d2_x", "d2_y", "d2_z", "d3_x", "d3_y", "d3_z",
    "f", "pre", "spt_1", "spt_2", "spt_3",
)
DEMO_COLUMNS: tuple[str, ...] = STATE_COLUMNS + ACTION_COLUMNS

# What the state's geometry means (``policies.features``); a model records the meaning it was
# trained on (model.json "state_geometry") and one trained on another is refused, since the same
# numbers would mean other lengths and other points b, c.
STATE_GEOMETRY = 2
STATE_GEOMETRIES: dict[int, str] = {
    1: "l_a, w_a the axes of the footprint's moment-equivalent ellipse; b, c at a ± l_a/4",
    2: "l_a, w_a the footprint's extents along its own axes; b, c halfway from the footprint's "
       "centroid a to the ends of its major axis",
}
N_STATE = len(STATE_COLUMNS)   # 12
N_ACTION = len(ACTION_COLUMNS)  # 17

# Action groups as reported in the paper's Table I (plus the gripper configuration).
ACTION_GROUPS: dict[str, tuple[str, ...]] = {
    "position": ("p_x", "p_y", "p_z"),
    "orientation": ACTION_COLUMNS[3:12],
    "gripper": ("f", "pre"),
    "pressure": ("spt_1", "spt_2", "spt_3"),
}
