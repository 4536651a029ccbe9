#!/usr/bin/env python3
"""Independent reference values for jouleplan's Newton-Euler code and forward kinematics.

Builds the reference robot (fixtures/robots/food-robot-6dof.json) as a Pinocchio model from its
standard D-H rows and link inertias, evaluates inverse dynamics (RNEA), the mass matrix (CRBA),
gravity and the velocity term on seeded random states within the joint limits, and writes
fixtures/reference/pinocchio-dynamics.json. The Rust test `dynamics::tests::agrees_with_pinocchio`
compares against it to 1e-9 N*m.

Pinocchio computes the rigid-body part only, so armature and friction are left out on both sides.

It also writes fixtures/reference/pinocchio-kinematics.json: the pose of the flange (the last D-H
frame) and of a tool centre point (the `tool` recorded in the file, given in the flange frame) on
seeded random joint vectors, from Pinocchio's forward kinematics (`framesForwardKinematics` on
operational frames added to the model). The Rust test
`kinematics::tests::fk_agrees_with_pinocchio` compares against it to 1e-12 m and 1e-12 rad.

    pip install pin==4.1.0 numpy
    python3 tools/pinocchio_reference.py
"""
import json
import pathlib

import numpy as np
import pinocchio as pin

ROOT = pathlib.Path(__file__).resolve().parent.parent
robot = json.loads((ROOT / "fixtures/robots/food-robot-6dof.json").read_text())


def dh_fixed(j):
    """The constant part Rz(offset) Tz(d) Tx(a) Rx(alpha) of a distal D-H transform."""
    rz = pin.SE3(pin.utils.rotate("z", j["offset"]), np.zeros(3))
    tz = pin.SE3(np.eye(3), np.array([0.0, 0.0, j.get("d_m", j.get("d"))]))
    tx = pin.SE3(np.eye(3), np.array([j["a"], 0.0, 0.0]))
    rx = pin.SE3(pin.utils.rotate("x", j["alpha"]), np.zeros(3))
    return rz * tz * tx * rx


model = pin.Model()
model.gravity = pin.Motion(np.array(robot["gravity"]), np.zeros(3))
parent, placement = 0, pin.SE3.Identity()
for i, (j, link) in enumerate(zip(robot["joints"], robot["known_dynamics"]["links"])):
    jid = model.addJoint(parent, pin.JointModelRZ(), placement, f"j{i + 1}")
    ixx, iyy, izz, ixy, ixz, iyz = link["inertia"]
    inertia_com = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    x = dh_fixed(j)
    model.appendBodyToJoint(jid, pin.Inertia(link["mass"], np.array(link["com"]), inertia_com), x)
    parent, placement = jid, x
data = model.createData()

rng = np.random.default_rng(20261213)
lo = np.array([j["q_min"] for j in robot["joints"]])
hi = np.array([j["q_max"] for j in robot["joints"]])
vmax = np.array([j["qd_max"] for j in robot["joints"]])
amax = np.array([j["qdd_max"] for j in robot["joints"]])
cases = []
for _ in range(50):
    q = rng.uniform(lo, hi)
    qd = rng.uniform(-vmax, vmax)
    qdd = rng.uniform(-amax, amax)
    tau = pin.rnea(model, data, q, qd, qdd).copy()
    m = pin.crba(model, data, q).copy()
    m = np.triu(m) + np.triu(m, 1).T
    g = pin.computeGeneralizedGravity(model, data, q).copy()
    cqd = pin.nonLinearEffects(model, data, q, qd).copy() - g
    cases.append({
        "q": q.tolist(), "qd": qd.tolist(), "qdd": qdd.tolist(),
        "tau_rigid": tau.tolist(), "mass_matrix": m.tolist(),
        "gravity": g.tolist(), "velocity": cqd.tolist(),
    })
out = {
    "about": "Pinocchio " + pin.__version__ + " reference values for the rigid-body dynamics of "
             "fixtures/robots/food-robot-6dof.json (no armature, no friction); made by "
             "tools/pinocchio_reference.py",
    "cases": cases,
}
(ROOT / "fixtures/reference/pinocchio-dynamics.json").write_text(json.dumps(out, indent=1) + "\n")
print(f"wrote {len(cases)} dynamics cases")

# Forward kinematics: the flange is D-H frame n, i.e. the last joint's frame placed by that
# joint's constant D-H part; the tool centre point is the flange composed with `tool`.
tool_position = np.array([0.012, -0.034, 0.156])
tool_quaternion_wxyz = np.array([0.9, 0.1, -0.3, 0.2])
tool_quaternion_wxyz /= np.linalg.norm(tool_quaternion_wxyz)
w, x, y, z = tool_quaternion_wxyz
tool = pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), tool_position)
last = model.njoints - 1
flange = dh_fixed(robot["joints"][-1])
fid_flange = model.addFrame(pin.Frame("flange", last, flange, pin.FrameType.OP_FRAME))
fid_tcp = model.addFrame(pin.Frame("tcp", last, flange * tool, pin.FrameType.OP_FRAME))
data = model.createData()


def pose(m):
    """{position_m, quaternion_wxyz} of an SE3, with w >= 0."""
    qt = pin.Quaternion(m.rotation)
    wxyz = np.array([qt.w, qt.x, qt.y, qt.z])
    if wxyz[0] < 0:
        wxyz = -wxyz
    return {"position_m": m.translation.tolist(), "quaternion_wxyz": wxyz.tolist()}


rng = np.random.default_rng(20270118)
fk_cases = []
for k in range(50):
    q = np.zeros(len(lo)) if k == 0 else rng.uniform(lo, hi)
    pin.framesForwardKinematics(model, data, q)
    fk_cases.append({
        "q": q.tolist(),
        "flange": pose(data.oMf[fid_flange]),
        "tcp": pose(data.oMf[fid_tcp]),
    })
fk_out = {
    "about": "Pinocchio " + pin.__version__ + " forward kinematics of "
             "fixtures/robots/food-robot-6dof.json: the flange (last D-H frame) and the tool "
             "centre point for `tool` (flange frame), base frame; made by "
             "tools/pinocchio_reference.py",
    "tool": {"position_m": tool_position.tolist(),
             "quaternion_wxyz": tool_quaternion_wxyz.tolist()},
    "cases": fk_cases,
}
(ROOT / "fixtures/reference/pinocchio-kinematics.json").write_text(
    json.dumps(fk_out, indent=1) + "\n")
print(f"wrote {len(fk_cases)} kinematics cases")
