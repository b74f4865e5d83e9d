"""The tactile sensor on its finger: from a pattern pose in the image to the part in the gripper.

Frames (all mm; :mod:`tacpat.coordinates` for the sensor and pattern frames):

tool (TCP)
    Between the Hand-E's finger pads: **x** the closing axis, **z** the approach (out of the
    flange, down when picking from above), **y = z x x**, along the pads: the paper's **Y**,
    defined here once. The part's Y offset in the gripper is its position along tool +y.
sensor
    On the finger ``sensor_mount.finger`` (-x or +x), looking across to the other finger (sensor z
    along +x or -x), image rows (sensor y) down the part's face = tool +z, so image columns
    (sensor x = sensor y cross sensor z) are: finger -x: sensor x = tool +y (= +Y); finger +x:
    sensor x = tool -y (= -Y). A real GelSight's own flips/rotation (``sensor.gelsight_mini``)
    must bring its image to this orientation.

The gel's rest surface (sensor z = 0) lies ``press`` inside the part's face: the face is pressed
into the gel, at sensor z = -press.
"""

from __future__ import annotations

import numpy as np

from tacpat.cell.transforms import inv, translation
from tacpat.coordinates import T_from_pose_2d

# Sensor axes as tool-frame vectors, per finger.
_SENSOR_AXES = {
    "-x": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),   # rows: sensor x, y, z
    "+x": np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]),
}


def paper_y_sign_in_image(finger: str) -> float:
    """+1 if image columns (sensor x) point along the paper's +Y (tool +y), else -1."""
    return float(_SENSOR_AXES[finger][0, 1])


def T_tool_sensor(mount, width_mm: float, press_mm: float | None = None) -> np.ndarray:
    """Sensor frame in the tool frame when the pads are ``width_mm`` apart (closed on a part).

    The gel's rest surface sits ``press`` inside the part face: the face touching the sensor is at
    tool x = -width/2 (finger -x) or +width/2 (finger +x).
    """
    press = mount.press_depth_mm if press_mm is None else press_mm
    axes = _SENSOR_AXES[mount.finger]
    side = -1.0 if mount.finger == "-x" else 1.0
    T = np.eye(4)
    T[:3, :3] = axes.T                    # columns: sensor axes in the tool frame
    T[:3, 3] = (side * (width_mm / 2.0 - press), mount.centre_y_mm, mount.centre_z_mm)
    return T


def tool_offset_of_image_point_mm(mount, x_mm: float, y_mm: float) -> np.ndarray:
    """Tool-frame vector (mm) from the gel's centre to the point (x, y) of the image plane.

    Moving the tool by it (in its own frame) brings that point of the held part's face to the
    gel's centre: along the pads (tool y) for image columns, along the approach (tool z) for rows.
    """
    axes = _SENSOR_AXES[mount.finger]
    return float(x_mm) * axes[0] + float(y_mm) * axes[1]


def T_sensor_pattern_from_pose(x_mm: float, y_mm: float, theta_deg: float, press_mm: float) -> np.ndarray:
    """The pattern frame in the sensor frame for an imprint at (x, y, theta): face at z = -press."""
    return translation(0.0, 0.0, -press_mm) @ T_from_pose_2d(x_mm, y_mm, theta_deg)


def pose_in_sensor(T_sensor_pattern: np.ndarray) -> tuple[float, float, float]:
    """(x_mm, y_mm, theta_deg) of a pattern lying on the gel, from its 3D pose in the sensor frame."""
    return (float(T_sensor_pattern[0, 3]), float(T_sensor_pattern[1, 3]),
            float(np.degrees(np.arctan2(T_sensor_pattern[1, 0], T_sensor_pattern[0, 0]))))


def T_tool_part_from_imprint(mount, T_part_pattern: np.ndarray, width_mm: float, x_mm: float = 0.0,
                             y_mm: float = 0.0, theta_deg: float = 0.0) -> np.ndarray:
    """The part in the gripper, from the pattern's pose in the image and its place on the part.

    (0, 0, 0) is the *nominal* grasp: the pattern centred on the gel, upright.
    """
    T_sensor_pattern = T_sensor_pattern_from_pose(x_mm, y_mm, theta_deg, mount.press_depth_mm)
    return T_tool_sensor(mount, width_mm) @ T_sensor_pattern @ inv(np.asarray(T_part_pattern, float))


def closing_width_mm(vertices_part_mm: np.ndarray, T_part_pattern: np.ndarray) -> float:
    """The part's extent along the closing axis (the pattern's z, into the part): pad distance."""
    n = np.asarray(T_part_pattern, float)[:3, 2]
    d = np.asarray(vertices_part_mm, float) @ n
    return float(d.max() - d.min())


def paper_y_ref_mm(T_tool_part_nominal: np.ndarray, T_tool_part: np.ndarray, T_part_pattern: np.ndarray) -> float:
    """The paper's Y refinement: how far the tool must move along its +y (the paper's Y).

    Measured where the paper measures it, at the pattern (the registration's translation): the
    pattern centre sits ``dy`` along tool +y from where the nominal grasp puts it, so the tool
    must go ``-dy`` along its y for the part to land where planned. A gripper displaced by +Y at
    the grasp (part at -Y in the gripper) gives Y_ref = +Y, as in the paper's Table II.
    """
    c = np.asarray(T_part_pattern, float)[:, 3]
    return float((T_tool_part_nominal @ c)[1] - (T_tool_part @ c)[1])
