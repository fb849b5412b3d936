"""Small built-in humanoids: the embedded default when no real robot files exist, and fast test models.

``toy_a`` is a 19-DoF serial humanoid with orthogonal hip axes (a Unitree-like
source); ``toy_b`` is a 20-DoF one with a 20 degree inclined hip-pitch axis, no waist
joint and a shoulder yaw (a LimX-like target), so every alignment term is exercised.
"""

from __future__ import annotations

import math


def _leg(side: str, incline_deg: float, order: tuple[str, ...]) -> str:
    s = 1 if side == "left" else -1
    a = math.radians(incline_deg)
    axes = {"hip_pitch": f"0 {math.cos(a):.6f} {-s * math.sin(a):.6f}", "hip_roll": "1 0 0", "hip_yaw": "0 0 1"}
    ranges = {"hip_pitch": "-2.5 2.5", "hip_roll": "-0.5 0.5", "hip_yaw": "-1.0 1.0"}
    hip = ""
    closing = ""
    for i, j in enumerate(order):
        body = f"{side}_{j}_link"
        hip += (f'<body name="{body}" pos="{"0 " + str(s * 0.09) + " -0.05" if i == 0 else "0 0 0"}">'
                f'<inertial pos="0 0 -0.02" mass="0.8" diaginertia="0.002 0.002 0.002"/>'
                f'<joint name="{side}_{j}_joint" axis="{axes[j]}" range="{ranges[j]}" armature="0.01"/>')
        closing += "</body>"
    knee = (f'<body name="{side}_knee_link" pos="0 0 -0.25">'
            f'<inertial pos="0 0 -0.12" mass="1.0" diaginertia="0.01 0.01 0.002"/>'
            f'<joint name="{side}_knee_joint" axis="0 1 0" range="-0.1 2.5" armature="0.02"/>'
            f'<body name="{side}_ankle_pitch_link" pos="0 0 -0.25">'
            f'<inertial pos="0 0 0" mass="0.2" diaginertia="0.0005 0.0005 0.0005"/>'
            f'<joint name="{side}_ankle_pitch_joint" axis="0 1 0" range="-0.8 0.6" armature="0.005"/>'
            f'<body name="{side}_ankle_roll_link" pos="0 0 -0.02">'
            f'<inertial pos="0.03 0 -0.02" mass="0.4" diaginertia="0.001 0.002 0.002"/>'
            f'<joint name="{side}_ankle_roll_joint" axis="1 0 0" range="-0.3 0.3" armature="0.005"/>'
            f"</body></body></body>")
    return hip + knee + closing


def _arm(side: str, with_yaw: bool) -> str:
    s = 1 if side == "left" else -1
    yaw = ""
    yaw_end = ""
    if with_yaw:
        yaw = (f'<body name="{side}_shoulder_yaw_link" pos="0 0 -0.05">'
               f'<inertial pos="0 0 -0.03" mass="0.3" diaginertia="0.0005 0.0005 0.0003"/>'
               f'<joint name="{side}_shoulder_yaw_joint" axis="0 0 1" range="-1.5 1.5" armature="0.003"/>')
        yaw_end = "</body>"
    return (f'<body name="{side}_shoulder_pitch_link" pos="0 {s * 0.15} 0.25">'
            f'<inertial pos="0 0 0" mass="0.3" diaginertia="0.0005 0.0005 0.0005"/>'
            f'<joint name="{side}_shoulder_pitch_joint" axis="0 1 0" range="-2.5 2.5" armature="0.003"/>'
            f'<body name="{side}_shoulder_roll_link" pos="0 {s * 0.03} 0">'
            f'<inertial pos="0 0 -0.08" mass="0.5" diaginertia="0.002 0.002 0.0005"/>'
            f'<joint name="{side}_shoulder_roll_joint" axis="1 0 0" range="{"-0.3 2.0" if s > 0 else "-2.0 0.3"}" armature="0.003"/>'
            + yaw +
            f'<body name="{side}_elbow_link" pos="0 0 -0.18">'
            f'<inertial pos="0 0 -0.08" mass="0.3" diaginertia="0.001 0.001 0.0003"/>'
            f'<joint name="{side}_elbow_joint" axis="0 1 0" range="-1.0 2.0" armature="0.003"/>'
            f'<body name="{side}_hand_link" pos="0 0 -0.18"><inertial pos="0 0 0" mass="0.1" diaginertia="0.0001 0.0001 0.0001"/></body>'
            f"</body>" + yaw_end + "</body></body>")


def xml(name: str) -> str:
    """MJCF text of a built-in robot."""
    if name == "toy_a":
        incline, order, waist, arm_yaw = 0.0, ("hip_pitch", "hip_roll", "hip_yaw"), True, False
    elif name == "toy_b":
        incline, order, waist, arm_yaw = 20.0, ("hip_pitch", "hip_roll", "hip_yaw"), False, True
    else:
        raise ValueError(f"unknown built-in robot {name!r}; valid: toy_a, toy_b")
    legs = _leg("left", incline, order) + _leg("right", incline, order)
    arms = _arm("left", arm_yaw) + _arm("right", arm_yaw)
    torso_inertial = '<inertial pos="0 0 0.15" mass="6" diaginertia="0.08 0.07 0.04"/>'
    if waist:
        upper = (f'<body name="torso_link" pos="0 0 0.05">{torso_inertial}'
                 f'<joint name="waist_yaw_joint" axis="0 0 1" range="-1.5 1.5" armature="0.01"/>{arms}</body>')
    else:
        upper = f'<body name="torso_link" pos="0 0 0.05">{torso_inertial}{arms}</body>'
    joints = []
    for side in ("left", "right"):
        joints += [f"{side}_{j}_joint" for j in order] + [f"{side}_knee_joint", f"{side}_ankle_pitch_joint",
                                                         f"{side}_ankle_roll_joint"]
    if waist:
        joints.append("waist_yaw_joint")
    for side in ("left", "right"):
        joints += [f"{side}_shoulder_pitch_joint", f"{side}_shoulder_roll_joint"]
        if arm_yaw:
            joints.append(f"{side}_shoulder_yaw_joint")
        joints.append(f"{side}_elbow_joint")
    acts = "".join(f'<motor name="{j}" joint="{j}" ctrllimited="true" ctrlrange="-60 60"/>' for j in joints)
    return (f'<mujoco model="{name}"><compiler angle="radian"/>'
            f'<worldbody><body name="pelvis" pos="0 0 0.62"><freejoint name="floating_base"/>'
            f'<inertial pos="0 0 0" mass="4" diaginertia="0.03 0.03 0.03"/>{legs}{upper}</body></worldbody>'
            f"<actuator>{acts}</actuator></mujoco>")
