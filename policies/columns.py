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
N_STATE = len(STATE_COLUMNS)   # 12
N_ACTION = len(ACTION_COLUMNS)  # 17

# Action groups as reported in the paper's Table I (plus the gripper configuration).
ACTION_GROUPS: dict[str, tuple[str, ...]] = {
    "position": ("p_x", "p_y", "p_z"),
    "orientation": ACTION_COLUMNS[3:12],
    "gripper": ("f", "pre"),
    "pressure": ("spt_1", "spt_2", "spt_3"),
}
