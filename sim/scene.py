"""The dual-arm scene: two iiwa14 arms rigidly holding a rod (MuJoCo + Pinocchio).

Both engines load the project's own MJCF (``allocator.robot.model_path("iiwa14")``):
MuJoCo composes two copies of it with ``MjSpec``, Pinocchio builds one model
per arm from the same file. Units: m, kg, N, N*m, rad, s. World axes: z up.

Layout (world frame):

* rod: a solid aluminium box 0.8 x 0.04 x 0.04 m (2700 kg/m^3 -> 3.456 kg,
  weight 33.90 N, the desired force of examples/paper.json), long axis = x,
  COM at ``com_start`` = [0, 0.7, 0] with identity orientation;
* arm-1 ("arm1", left) grasps at object-frame x = -0.25, arm-2 at +0.25, the
  flange pointing down (flange z = -world z). Grasp frame = flange (no tool, no
  tool mass), so the Pinocchio and MuJoCo models need no extra body;
* bases at x = -/+0.45, y = 0, z = -0.26, so both the start and the goal
  ([0, 0.4, 0.3]) sit mid-reach, away from the joint limits (checked by
  ``Scene.ik`` and reported as ``joint_limit_margin``).

Grasps are weld equality constraints (MuJoCo's analogue of the paper's
Grasp-Fix plugin) between each arm's link7 and the rod, anchored at the grasp
point. A weld's relative pose defaults to the model's zero configuration, so
after the IK ``Scene.reset`` writes the grasp pose into ``eq_data``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import pinocchio as pin

from allocator.robot import FLANGE, base_model, model_path

N_JOINTS = 7
ARM_NAMES = ("arm1", "arm2")
RATINGS = (320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0)  # iiwa14 R820 [N*m]
GRASP_ROTATION = np.diag([1.0, -1.0, -1.0])  # flange axes in the world: z down
# Preferred posture (elbow up, wrist bent) used by the IK and the null-space term.
Q_PREFERRED = np.array([np.pi / 2, 0.6, 0.0, -1.4, 0.0, 0.9, -np.pi / 2])


@dataclass
class SceneConfig:
    """Everything that defines the scene (SI units, world frame)."""

    rod_size: tuple = (0.8, 0.04, 0.04)  # full lengths [m]
    rod_density: float = 2700.0  # aluminium [kg/m^3]
    com_start: tuple = (0.0, 0.7, 0.0)
    com_goal: tuple = (0.0, 0.4, 0.3)
    grasp_offset: float = 0.25  # |object-frame x| of each grasp [m]
    base_positions: tuple = ((-0.45, 0.0, -0.26), (0.45, 0.0, -0.26))
    torque_limits: tuple = (RATINGS, RATINGS)  # per arm [N*m], MuJoCo ctrlrange and allocator
    timestep: float = 0.001  # [s], control and simulation at 1 kHz
    # Stiff welds: timeconst 2 dt (the smallest MuJoCo allows) and impedance
    # near 1, so the grasp gives way by ~0.01 mm under 25 N.
    weld_solref: tuple = (0.002, 1.0)
    weld_solimp: tuple = (0.99, 0.9999, 0.001, 0.5, 2.0)
    cameras: bool = True

    @property
    def rod_mass(self) -> float:
        sx, sy, sz = self.rod_size
        return self.rod_density * sx * sy * sz

    @property
    def rod_inertia(self) -> np.ndarray:
        """Principal inertia about the COM, object axes [kg m^2]."""
        sx, sy, sz = self.rod_size
        m = self.rod_mass
        return m / 12.0 * np.array([sy**2 + sz**2, sx**2 + sz**2, sx**2 + sy**2])

    def grasp_points(self) -> np.ndarray:
        """Grasp points in object axes, (2, 3) [m]."""
        return np.array([[-self.grasp_offset, 0.0, 0.0], [self.grasp_offset, 0.0, 0.0]])


def _arm_spec(prefix: str) -> mujoco.MjSpec:
    """One iiwa14 arm from the project's MJCF, without its motors and keyframes."""
    child = mujoco.MjSpec.from_file(model_path("iiwa14"))
    for a in list(child.actuators):
        child.delete(a)
    for k in list(child.keys):
        child.delete(k)
    child.option.timestep = 0.001
    return child


def build_spec(cfg: SceneConfig) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = "coopload_dual_iiwa14"
    spec.option.timestep = cfg.timestep
    spec.option.gravity = [0.0, 0.0, -9.81]
    # no geom collides (every contype/conaffinity is 0): skip the collision pass
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.worldbody.add_light(pos=[0, 0.3, 2.5], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.05], pos=[0, 0.3, -0.26],
                            rgba=[0.85, 0.87, 0.9, 1], contype=0, conaffinity=0)
    for name, base, limits in zip(ARM_NAMES, cfg.base_positions, cfg.torque_limits):
        frame = spec.worldbody.add_frame(pos=list(base))
        frame.attach_body(_arm_spec(name).body("base"), f"{name}/", "")
        for j in range(N_JOINTS):
            lim = float(limits[j])
            spec.add_actuator(name=f"{name}/motor{j + 1}", target=f"{name}/joint{j + 1}",
                              trntype=mujoco.mjtTrn.mjTRN_JOINT, ctrllimited=1, ctrlrange=[-lim, lim],
                              forcelimited=1, forcerange=[-lim, lim])
    sx, sy, sz = cfg.rod_size
    rod = spec.worldbody.add_body(name="rod", pos=list(cfg.com_start))
    rod.add_freejoint(name="rod_free")
    rod.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx / 2, sy / 2, sz / 2],
                 density=cfg.rod_density, rgba=[0.75, 0.78, 0.82, 1], contype=0, conaffinity=0)
    for i, name in enumerate(ARM_NAMES):
        rod.add_site(name=f"grasp{i + 1}", pos=list(cfg.grasp_points()[i]), size=[0.012, 0.012, 0.012],
                     rgba=[0.1, 0.4, 0.9, 1])
        spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name=f"grasp{i + 1}", name1=f"{name}/link7",
                          name2="rod", objtype=mujoco.mjtObj.mjOBJ_BODY,
                          solref=list(cfg.weld_solref), solimp=list(cfg.weld_solimp))
    if cfg.cameras:
        spec.worldbody.add_camera(name="front", pos=[0.0, 1.95, 0.55], xyaxes=[-1, 0, 0, 0, -0.15, 1])
        spec.worldbody.add_camera(name="side", pos=[1.9, 1.2, 0.6], xyaxes=[-0.5, 0.866, 0, -0.15, -0.09, 1])
    return spec


@dataclass
class ArmModel:
    """One arm's Pinocchio model on its base (base frame = world axes, translated)."""

    name: str
    base: np.ndarray  # base position in the world [m]
    model: pin.Model
    data: pin.Data
    frame: int  # the flange frame id
    qadr: int  # MuJoCo qpos address of joint1
    dadr: int  # MuJoCo dof address of joint1
    torque_limit: np.ndarray
    q_low: np.ndarray = field(default=None)
    q_high: np.ndarray = field(default=None)


class Scene:
    """The compiled MuJoCo model and data, the two Pinocchio arm models, the IK."""

    def __init__(self, cfg: SceneConfig | None = None):
        self.cfg = cfg or SceneConfig()
        self.spec = build_spec(self.cfg)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arms = []
        for name, base, lim in zip(ARM_NAMES, self.cfg.base_positions, self.cfg.torque_limits):
            pm = pin.Model(base_model("iiwa14"))
            pm.effortLimit = np.array(lim, dtype=float)
            j1 = m.joint(f"{name}/joint1")
            self.arms.append(ArmModel(
                name=name, base=np.array(base, dtype=float), model=pm, data=pm.createData(),
                frame=pm.getFrameId(FLANGE), qadr=int(j1.qposadr[0]), dadr=int(j1.dofadr[0]),
                torque_limit=np.array(lim, dtype=float),
                q_low=pm.lowerPositionLimit.copy(), q_high=pm.upperPositionLimit.copy()))
        rod_joint = m.joint("rod_free")
        self.rod_qadr = int(rod_joint.qposadr[0])
        self.rod_dadr = int(rod_joint.dofadr[0])
        self.rod_body = m.body("rod").id
        self.link7 = [m.body(f"{n}/link7").id for n in ARM_NAMES]
        self.weld = [m.equality(f"grasp{i + 1}").id for i in range(2)]
        self.rod_mass = float(m.body_mass[self.rod_body])
        self.rod_inertia = np.array(m.body_inertia[self.rod_body])
        self.q_start = None

    # -- kinematics ----------------------------------------------------------

    def grasp_targets(self, com) -> list[tuple[np.ndarray, np.ndarray]]:
        """World pose (position, rotation) of each flange for a rod COM at ``com`` (identity orientation)."""
        com = np.asarray(com, dtype=float)
        return [(com + r, GRASP_ROTATION) for r in self.cfg.grasp_points()]

    def flange_pose(self, arm: ArmModel, q) -> pin.SE3:
        pin.framesForwardKinematics(arm.model, arm.data, np.asarray(q, dtype=float))
        p = arm.data.oMf[arm.frame]
        return pin.SE3(p.rotation, p.translation + arm.base)

    def ik(self, arm: ArmModel, position, rotation, q0=None, iters=2000) -> np.ndarray:
        """Damped least-squares IK for the flange pose, with a null-space pull to Q_PREFERRED."""
        q = (Q_PREFERRED if q0 is None else np.asarray(q0, dtype=float)).copy()
        target = pin.SE3(np.asarray(rotation, dtype=float), np.asarray(position, dtype=float) - arm.base)
        m, d = arm.model, arm.data
        for _ in range(iters):
            pin.computeJointJacobians(m, d, q)
            pin.updateFramePlacements(m, d)
            cur = d.oMf[arm.frame]
            err = np.concatenate([target.translation - cur.translation,
                                  pin.log3(target.rotation @ cur.rotation.T)])
            jac = pin.getFrameJacobian(m, d, arm.frame, pin.LOCAL_WORLD_ALIGNED)
            lam = 1e-4 if np.linalg.norm(err) > 1e-3 else 1e-10  # damped far away, exact near
            jinv = jac.T @ np.linalg.inv(jac @ jac.T + lam * np.eye(6))
            dq = jinv @ err + (np.eye(7) - jinv @ jac) @ (0.1 * (Q_PREFERRED - q))
            step = np.linalg.norm(dq)
            if step > 0.2:  # small steps: stay on the branch near Q_PREFERRED
                dq *= 0.2 / step
            q = np.clip(q + dq, arm.q_low, arm.q_high)
            if np.linalg.norm(err) < 1e-12:
                break
        if np.linalg.norm(err) > 1e-9:
            raise RuntimeError(f"IK for {arm.name} did not converge (error {np.linalg.norm(err):.2e})")
        return q

    def configuration(self, com) -> list[np.ndarray]:
        """Joint positions of both arms holding the rod with its COM at ``com``."""
        return [self.ik(arm, p, r) for arm, (p, r) in zip(self.arms, self.grasp_targets(com))]

    def joint_limit_margin(self, qs) -> float:
        """Smallest distance to a joint limit over the given configurations [rad]."""
        return float(min(np.min(np.minimum(q - a.q_low, a.q_high - q)) for a, q in zip(self.arms, qs)))

    # -- state -----------------------------------------------------------------

    def reset(self):
        """Arms at the start configuration, rod at com_start, welds at the grasp pose."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        if self.q_start is None:
            self.q_start = self.configuration(self.cfg.com_start)
        for arm, q in zip(self.arms, self.q_start):
            d.qpos[arm.qadr : arm.qadr + N_JOINTS] = q
        d.qpos[self.rod_qadr : self.rod_qadr + 3] = self.cfg.com_start
        d.qpos[self.rod_qadr + 3 : self.rod_qadr + 7] = [1, 0, 0, 0]
        mujoco.mj_kinematics(m, d)
        # weld data: anchor (in the rod frame), pose of the anchor in link7, torquescale
        for i, (eq, body) in enumerate(zip(self.weld, self.link7)):
            anchor = self.cfg.grasp_points()[i]
            anchor_world = d.xpos[self.rod_body] + d.xmat[self.rod_body].reshape(3, 3) @ anchor
            r1 = d.xmat[body].reshape(3, 3)
            relpos = r1.T @ (anchor_world - d.xpos[body])
            q1inv = np.zeros(4)
            mujoco.mju_negQuat(q1inv, d.xquat[body])
            relquat = np.zeros(4)
            mujoco.mju_mulQuat(relquat, q1inv, d.xquat[self.rod_body])
            m.eq_data[eq, 0:3] = anchor
            m.eq_data[eq, 3:6] = relpos
            m.eq_data[eq, 6:10] = relquat
            m.eq_data[eq, 10] = 1.0  # torquescale
        mujoco.mj_forward(m, d)
        return d

    def weld_error(self) -> float:
        """Largest weld constraint violation at the current state [m or rad]."""
        d = self.data
        rows = d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        return float(np.max(np.abs(d.efc_pos[: d.nefc][rows]))) if np.any(rows) else 0.0
