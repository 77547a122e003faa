"""The multi-arm scene: K robot arms of any library robot rigidly holding one box (MuJoCo + Pinocchio).

Both engines load each robot's own description (``coopload.robots.library``): MuJoCo
composes one copy per arm with ``MjSpec.attach_body`` (``coopload.sim.robots.arm_spec``:
meshes resolved, locked joints fixed, a ``flange`` site), Pinocchio builds the
reduced model per arm (``coopload.robots.library.pinocchio_model``). Units: m, kg, N,
N*m, rad, s. World axes: z up.

The paper's layout (the default, ``robots = ("iiwa14", "iiwa14")``):

* rod: a solid aluminium box 0.8 x 0.04 x 0.04 m (2700 kg/m^3 -> 3.456 kg,
  weight 33.90 N, the desired force of examples/paper.json), long axis = x,
  COM at ``com_start`` = [0, 0.7, 0] with identity orientation;
* arm-1 ("arm1", left) grasps at object-frame x = -0.25, arm-2 at +0.25, the
  flange pointing down (flange z = -world z). Grasp frame = flange (no tool, no
  tool mass), so the Pinocchio and MuJoCo models need no extra body;
* bases at x = -/+0.45, y = 0, z = -0.26, so both the start and the goal
  ([0, 0.4, 0.3]) sit mid-reach, away from the joint limits (checked by
  ``Scene.ik`` and reported as ``joint_limit_margin``); posture Q_PREFERRED.

Any other team (any K, any mix of robots; ``base_positions`` None) is placed by
one rule (``coopload.robots.placement.suggested_base``, which ``coopload place`` also suggests
bases by), per arm i with grasp point r_i (object frame) and robot reach R_i
(``coopload.robots.placement.reach``: the largest shoulder-to-flange distance, the shoulder being
the first joint with a horizontal axis):

* c_i = the grasp point's world position halfway between start and goal;
  u_i = the horizontal direction from the object's centre to the grasp point;
* base at c_i + f R_i u_i, lowered so that the shoulder is at
  c_i's height, and turned about the vertical so that its x axis points at c_i
  (yaw atan2(-u_y, -u_x)): the arm faces the object from outside it and reaches in
  over its grasp point;
* grasp orientation: the flange's approach axis down (z, as in the paper layout's
  ``GRASP_ROTATION``; x for the z1) and its other axis (x; z for the z1) along the
  horizontal from the base to the grasp (``coopload.sim.robots.grasp_rotation``);
* IK from a nominal posture (``coopload.sim.robots.NOMINAL``, joint 1 turned toward the
  grasp; robots without one get the best of seeded IK solutions), solved at the
  trajectory's midpoint (``nominal_posture``),
  with a null-space pull toward it; the goal configuration is the controller's
  null-space posture; the joint-limit margin at start and goal must be at least
  MIN_MARGIN. f is the first of BASE_REACH_FRACTIONS (0.55, then 0.45, 0.65) for which
  it is; if none, ``SceneError``.

Grasps are weld equality constraints (MuJoCo's analogue of the paper's
Grasp-Fix plugin) between each arm's flange body and the box, anchored at the
grasp point. A weld's relative pose defaults to the model's zero configuration, so
after the IK ``Scene.reset`` writes the grasp pose into ``eq_data``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import pinocchio as pin

from coopload.robots import library, placement

from coopload.sim import robots as sim_robots

N_JOINTS = 7  # the iiwa14's (the paper layout); other robots have their own count
ARM_NAMES = ("arm1", "arm2")  # the paper layout's arms; a K-arm team is arm1 ... armK
RATINGS = (320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0)  # iiwa14 R820 [N*m]
GRASP_ROTATION = np.diag([1.0, -1.0, -1.0])  # flange axes in the world: z down
# Preferred posture (elbow up, wrist bent) used by the IK and the null-space term.
Q_PREFERRED = np.array([np.pi / 2, 0.6, 0.0, -1.4, 0.0, 0.9, -np.pi / 2])
PAPER_TEAM = ("iiwa14", "iiwa14")
PAPER_BASES = ((-0.45, 0.0, -0.26), (0.45, 0.0, -0.26))
PAPER_LIMITS = (RATINGS, RATINGS)
BASE_REACH_FRACTIONS = placement.BASE_REACH_FRACTIONS  # base-to-grasp distance / reach, tried in order
MIN_MARGIN = 0.1  # [rad] least distance to a joint limit at start and goal (the rule above)


class SceneError(ValueError):
    """A team the scene cannot build or place (the message names the field)."""


def arm_names(k: int) -> tuple[str, ...]:
    return tuple(f"arm{i + 1}" for i in range(k))


@dataclass
class SceneConfig:
    """Everything that defines the scene (SI units, world frame)."""

    rod_size: tuple = (0.8, 0.04, 0.04)  # full lengths [m]
    rod_density: float = 2700.0  # aluminium [kg/m^3]
    com_start: tuple = (0.0, 0.7, 0.0)
    com_goal: tuple = (0.0, 0.4, 0.3)
    grasp_offset: float = 0.25  # |object-frame x| of each grasp [m] (two arms, +-x)
    robots: tuple = PAPER_TEAM  # library robot per arm (coopload.robots.library.describe)
    grasps: tuple | None = None  # object-frame grasp points, one per arm [m]; None: +-grasp_offset on x
    base_positions: tuple | None = None  # per arm [m]; None: PAPER_BASES for the paper team, else the rule
    # per arm [N*m], MuJoCo ctrlrange and allocator; None, or PAPER_LIMITS with another team: the ratings
    torque_limits: tuple | None = PAPER_LIMITS
    timestep: float = 0.001  # [s], control and simulation at 1 kHz
    # Stiff welds: timeconst 2 dt (the smallest MuJoCo allows) and impedance
    # near 1, so the grasp gives way by ~0.01 mm under 25 N.
    weld_solref: tuple = (0.002, 1.0)
    weld_solimp: tuple = (0.99, 0.9999, 0.001, 0.5, 2.0)
    cameras: bool = True
    # A lab's own cell (coopload/sim/request.py builds these from an allocation request):
    cylinder: tuple | None = None  # (radius, length along object z) [m]: a cylinder instead of the rod_size box
    object_mass: float | None = None  # [kg]; None: rod_density times the shape's volume
    object_inertia: tuple | None = None  # principal moments about the COM, object axes [kg m^2]; None: uniform
    object_com: tuple = (0.0, 0.0, 0.0)  # COM in the shape's frame [m] (the shape is drawn at -object_com)
    base_orientations: tuple | None = None  # per arm (w, x, y, z) with base_positions; None: world-aligned
    q: tuple | None = None  # per arm joint positions holding the object at com_start (no IK); with base_positions
    motor_limits: tuple | None = None  # per arm MuJoCo ctrlrange [N*m]; None: the torque limits

    @property
    def rod_mass(self) -> float:
        if self.object_mass is not None:
            return float(self.object_mass)
        if self.cylinder is not None:
            r, length = self.cylinder
            return self.rod_density * np.pi * r * r * length
        sx, sy, sz = self.rod_size
        return self.rod_density * sx * sy * sz

    @property
    def rod_inertia(self) -> np.ndarray:
        """Principal inertia about the COM, object axes [kg m^2]."""
        if self.object_inertia is not None:
            return np.array(self.object_inertia, dtype=float)
        m = self.rod_mass
        if self.cylinder is not None:
            r, length = self.cylinder
            side = m * (3.0 * r * r + length * length) / 12.0
            return np.array([side, side, 0.5 * m * r * r])
        sx, sy, sz = self.rod_size
        return m / 12.0 * np.array([sy**2 + sz**2, sx**2 + sz**2, sx**2 + sy**2])

    def limits(self) -> tuple:
        """The torque limits per arm [N*m]: ``torque_limits``, or each robot's ratings (see the field)."""
        if self.torque_limits is None or (self.torque_limits is PAPER_LIMITS and tuple(self.robots) != PAPER_TEAM):
            return team_ratings(self.robots)
        return self.torque_limits

    def grasp_points(self) -> np.ndarray:
        """Grasp points in object axes, (K, 3) [m]."""
        if self.grasps is not None:
            return np.array(self.grasps, dtype=float).reshape(-1, 3)
        return np.array([[-self.grasp_offset, 0.0, 0.0], [self.grasp_offset, 0.0, 0.0]])


def _describe(name: str) -> library.RobotDescription:
    try:
        return library.describe(name)
    except library.UnknownRobot as exc:
        raise SceneError(f"robots: {exc}") from None


def team_ratings(names) -> tuple:
    """Each robot's |tau| ratings [N*m] (``coopload.sim.robots.ratings``), one tuple per arm."""
    return tuple(tuple(float(x) for x in sim_robots.ratings(_describe(n))) for n in names)


def build_spec(cfg: SceneConfig, layout: "Layout | None" = None) -> mujoco.MjSpec:
    """The composed scene: every arm on its base, motors at the ratings, the box and the grasp welds."""
    layout = layout if layout is not None else Layout.of(cfg)
    spec = mujoco.MjSpec()
    k = len(layout.names)
    spec.modelname = ("coopload_dual_iiwa14" if tuple(cfg.robots) == PAPER_TEAM
                      else "coopload_" + "_".join(cfg.robots))
    spec.option.timestep = cfg.timestep
    spec.option.gravity = [0.0, 0.0, -9.81]
    # no geom collides (every contype/conaffinity is 0): skip the collision pass
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    floor = min(b[2] for b in layout.bases)
    spec.worldbody.add_light(pos=[0, 0.3, 2.5], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    # a floor grid of 0.1 m squares (visual only: the floor collides with nothing), a sky that is not black
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.86, 0.88, 0.91], rgb2=[0.74, 0.77, 0.81], width=64, height=64)
    spec.add_material(name="grid", texrepeat=[20, 20], textures=["", "grid"])
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.72, 0.8, 0.9], rgb2=[0.2, 0.24, 0.3], width=64, height=64)
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.05], pos=[0, 0.3, floor],
                            material="grid", contype=0, conaffinity=0)
    motors = cfg.torque_limits if cfg.motor_limits is None else cfg.motor_limits
    for name, base, quat, limits, arm in zip(layout.names, layout.bases, layout.quats(), motors, layout.specs):
        frame = spec.worldbody.add_frame(pos=list(base), quat=list(quat))
        frame.attach_body(arm.spec.body(arm.root), f"{name}/", "")
        if len(limits) != len(arm.joints):
            raise SceneError(f"torque_limits: {len(limits)} entries for {name}; it has {len(arm.joints)} joints")
        for j, joint in enumerate(arm.joints):
            lim = float(limits[j])
            spec.add_actuator(name=f"{name}/motor{j + 1}", target=f"{name}/{joint}",
                              trntype=mujoco.mjtTrn.mjTRN_JOINT, ctrllimited=1, ctrlrange=[-lim, lim],
                              forcelimited=1, forcerange=[-lim, lim])
    rod = _add_object(spec, cfg)
    for i, (name, arm) in enumerate(zip(layout.names, layout.specs)):
        rod.add_site(name=f"grasp{i + 1}", pos=list(cfg.grasp_points()[i]), size=[0.012, 0.012, 0.012],
                     rgba=[0.1, 0.4, 0.9, 1])
        spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name=f"grasp{i + 1}", name1=f"{name}/{arm.flange_body}",
                          name2="rod", objtype=mujoco.mjtObj.mjOBJ_BODY,
                          solref=list(cfg.weld_solref), solimp=list(cfg.weld_solimp))
    if cfg.cameras:
        add_cameras(spec, layout, cfg)
    return spec


def _add_object(spec: mujoco.MjSpec, cfg: SceneConfig):
    """The held object: a free body with its COM at the body origin (com_start), the box or cylinder
    drawn at -object_com; its mass and principal inertia given explicitly when the config gives them."""
    rod = spec.worldbody.add_body(name="rod", pos=list(cfg.com_start))
    rod.add_freejoint(name="rod_free")
    look = dict(rgba=[0.75, 0.78, 0.82, 1], contype=0, conaffinity=0, pos=[-float(c) for c in cfg.object_com])
    if cfg.cylinder is not None:
        size, kind = [cfg.cylinder[0], cfg.cylinder[1] / 2, 0.0], mujoco.mjtGeom.mjGEOM_CYLINDER
    else:
        size, kind = [x / 2 for x in cfg.rod_size], mujoco.mjtGeom.mjGEOM_BOX
    if cfg.object_mass is None and cfg.object_inertia is None and not any(cfg.object_com):
        rod.add_geom(type=kind, size=size, density=cfg.rod_density, **look)
        return rod
    rod.add_geom(type=kind, size=size, mass=0.0, **look)  # drawn only: the body's inertia is explicit
    rod.explicitinertial = True
    rod.mass = cfg.rod_mass
    rod.inertia = [float(x) for x in cfg.rod_inertia]
    rod.ipos = [0.0, 0.0, 0.0]
    rod.iquat = [1.0, 0.0, 0.0, 0.0]
    return rod


#: the arms' colours, in arm order, for meshes that come without a material or colour of their own
ARM_COLOURS = ((0.93, 0.5, 0.13, 1.0), (0.2, 0.47, 0.82, 1.0), (0.25, 0.65, 0.33, 1.0), (0.65, 0.35, 0.72, 1.0))
_PLAIN = (0.5, 0.5, 0.5, 1.0)  # MuJoCo's default geom colour


def tint_plain_geoms(model: mujoco.MjModel, names) -> None:
    """Give arm i (bodies ``names[i]/...``) ARM_COLOURS[i] on its geoms that have no material and MuJoCo's
    default grey; a robot's own colours and materials are kept. Visual only (no geom collides)."""
    prefix = {name + "/": ARM_COLOURS[i % len(ARM_COLOURS)] for i, name in enumerate(names)}
    plain = np.array(_PLAIN, dtype=np.float32)
    for g in range(model.ngeom):
        if model.geom_matid[g] >= 0 or not np.array_equal(model.geom_rgba[g], plain):
            continue
        body = model.body(model.geom_bodyid[g]).name
        rgba = next((c for p, c in prefix.items() if body.startswith(p)), None)
        if rgba is not None:
            model.geom_rgba[g] = rgba


def _look_at(spec, name: str, target, azimuth: float, elevation: float, distance: float) -> None:
    """A camera ``distance`` [m] from ``target``, seen from ``azimuth`` (from +x towards +y) and ``elevation``
    (up from the horizontal) [rad], upright."""
    target = np.asarray(target, dtype=float)
    back = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    x = np.cross(-back, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(back, x)
    spec.worldbody.add_camera(name=name, pos=(target + distance * back).tolist(), xyaxes=[*x, *y], fovy=45.0)


def add_cameras(spec, layout: "Layout", cfg: SceneConfig) -> None:
    """``front`` and ``side``, framed on the object and every arm: ``front`` across the team from +y, the
    whole of it in view; ``side`` lower and nearer, on arm-1's grasp, so that the grasp shows."""
    com = np.asarray(cfg.com_start, dtype=float)
    grasps = com + np.asarray(cfg.grasp_points(), dtype=float)
    bases = np.asarray(layout.bases, dtype=float)
    top = max(com[2], float(grasps[:, 2].max())) + 0.55  # the arms' elbows rise above the grasps
    pts = np.vstack([bases, grasps, com, [*com[:2], top]])
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    radius = float(np.max(np.linalg.norm(pts - centre, axis=1)))
    fit = radius / np.sin(np.radians(22.5))  # the bounding sphere inside the 45 deg field of view
    _look_at(spec, "front", centre, np.radians(90.0), np.radians(15.0), 0.85 * fit)
    g1 = grasps[0]
    out = g1 - com  # arm-1's grasp seen from outside the object, from its own side
    azimuth = float(np.arctan2(out[1], out[0])) if np.linalg.norm(out[:2]) > 1e-6 else 0.0
    _look_at(spec, "side", g1, azimuth + np.radians(90.0), np.radians(5.0), 0.5 * fit)


def solve_ik(model: pin.Model, data: pin.Data, frame: int, base, position, rotation, q_pref, *, q_low, q_high,
             q0=None, iters: int = 2000, pull: float = 0.1, tol: float = 1e-12):
    """Damped least-squares IK for the flange pose (world, base world-aligned at ``base``), with a
    null-space pull toward ``q_pref``; stops once |error| < ``tol``. Returns (q, |error|): pose
    error in m and rad combined."""
    q = (np.asarray(q_pref, dtype=float) if q0 is None else np.asarray(q0, dtype=float)).copy()
    q_pref = np.asarray(q_pref, dtype=float)
    target = pin.SE3(np.asarray(rotation, dtype=float), np.asarray(position, dtype=float) - np.asarray(base))
    eye = np.eye(model.nv)
    err = np.full(6, np.inf)
    for _ in range(iters):
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        cur = data.oMf[frame]
        err = np.concatenate([target.translation - cur.translation, pin.log3(target.rotation @ cur.rotation.T)])
        jac = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)
        lam = 1e-4 if np.linalg.norm(err) > 1e-3 else 1e-10  # damped far away, exact near
        jinv = jac.T @ np.linalg.inv(jac @ jac.T + lam * np.eye(6))
        dq = jinv @ err + (eye - jinv @ jac) @ (pull * (q_pref - q))
        step = np.linalg.norm(dq)
        if step > 0.2:  # small steps: stay on the branch near q_pref
            dq *= 0.2 / step
        q = np.clip(q + dq, q_low, q_high)
        if np.linalg.norm(err) < tol:
            break
    return q, float(np.linalg.norm(err))


RULE_IK_TOL = 1e-10  # rule-placed arms: with the null-space pull the error stalls above 1e-12


@dataclass
class Layout:
    """Who stands where: per arm its name, robot description, MuJoCo arm spec, base position
    [m, world], base yaw about world z [rad] and nominal posture [rad] (the rule: module docstring)."""

    names: tuple
    descs: list
    specs: list
    bases: list
    postures: list
    placed_by_rule: bool  # False only for the paper layout (two iiwa14 on PAPER_BASES)
    yaws: list = field(default_factory=list)
    orientations: list | None = None  # per arm base (w, x, y, z) (a cell's own bases); None: from yaws

    def quats(self) -> list:
        """Each base's orientation in the world, (w, x, y, z)."""
        if self.orientations is not None:
            return [tuple(float(x) for x in o) for o in self.orientations]
        return [tuple(placement.yaw_quaternion(y)) for y in self.yaws]

    @classmethod
    def of(cls, cfg: SceneConfig) -> "Layout":
        robots = tuple(cfg.robots)
        grasps = cfg.grasp_points()
        if not robots:
            raise SceneError("robots: at least one robot")
        if len(grasps) != len(robots):
            raise SceneError(f"robots: {len(robots)} robots for {len(grasps)} grasp points; give one per grasp")
        descs = [_describe(n) for n in robots]
        if len(cfg.limits()) != len(robots):
            raise SceneError(f"torque_limits: {len(cfg.limits())} arms' limits for {len(robots)} robots")
        try:
            specs = [sim_robots.arm_spec(d) for d in descs]
        except sim_robots.RobotModelError as exc:
            raise SceneError(f"robots: {exc}") from None
        names = ARM_NAMES if len(robots) == 2 else arm_names(len(robots))
        paper = robots == PAPER_TEAM
        yaws = [0.0] * len(robots)
        if cfg.base_positions is not None:
            if len(cfg.base_positions) != len(robots):
                raise SceneError(f"base_positions: {len(cfg.base_positions)} for {len(robots)} arms")
            bases = [np.array(b, dtype=float) for b in cfg.base_positions]
        elif paper:
            bases = [np.array(b, dtype=float) for b in PAPER_BASES]
        else:
            bases, yaws = [], []
            mid = 0.5 * (np.asarray(cfg.com_start, float) + np.asarray(cfg.com_goal, float))
            postures = []
            for name, d, r in zip(names, descs, grasps):
                base, yaw, q_pref = _place_arm(cfg, name, d, r, mid)
                bases.append(base)
                yaws.append(yaw)
                postures.append(q_pref)
        if cfg.base_positions is not None or paper:
            postures = [Q_PREFERRED.copy() if paper and cfg.base_positions is None else None for _ in robots]
        if cfg.q is not None:  # a cell's own: placed already, q is the posture
            if cfg.base_positions is None or len(cfg.q) != len(robots):
                raise SceneError(f"q: one joint vector per arm ({len(robots)}), with base_positions")
            postures = [np.array(q, dtype=float) for q in cfg.q]
        orientations = None
        if cfg.base_orientations is not None:
            if len(cfg.base_orientations) != len(robots):
                raise SceneError(f"base_orientations: {len(cfg.base_orientations)} for {len(robots)} arms")
            orientations = [np.asarray(o, dtype=float) / np.linalg.norm(o) for o in cfg.base_orientations]
        return cls(names, descs, specs, bases, postures,
                   placed_by_rule=cfg.q is None and not (paper and cfg.base_positions is None), yaws=yaws,
                   orientations=orientations)


@dataclass
class ArmModel:
    """One arm's Pinocchio model on its base: the base frame is the world's axes translated to
    ``base``; a base yaw (the placement rule) is built into the model's first joint placement,
    so that every frame, Jacobian and bias of ``model`` is in world axes."""

    name: str
    base: np.ndarray  # base position in the world [m]
    model: pin.Model
    data: pin.Data
    frame: int  # the flange frame id
    qadr: int  # MuJoCo qpos address of the arm's first joint
    dadr: int  # MuJoCo dof address of the arm's first joint
    torque_limit: np.ndarray
    q_low: np.ndarray = field(default=None)
    q_high: np.ndarray = field(default=None)
    robot: str = "iiwa14"
    q_pref: np.ndarray = field(default=None)  # nominal posture: IK seed and null-space target [rad]
    flange_body: str = "link7"  # MuJoCo body (unprefixed) that carries the flange site
    base_quat: tuple = (1.0, 0.0, 0.0, 0.0)  # base orientation in the world (w, x, y, z)


class Scene:
    """The compiled MuJoCo model and data, one Pinocchio model per arm, the IK."""

    def __init__(self, cfg: SceneConfig | None = None):
        self.cfg = cfg or SceneConfig()
        self.cfg.torque_limits = self.cfg.limits()
        self.layout = layout = Layout.of(self.cfg)
        self.spec = build_spec(self.cfg, layout)
        self.model = self.spec.compile()
        tint_plain_geoms(self.model, layout.names)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arms = []
        for name, desc, arm, base, quat, lim, q_pref in zip(layout.names, layout.descs, layout.specs, layout.bases,
                                                             layout.quats(), self.cfg.torque_limits, layout.postures):
            pm = _turned(library.pinocchio_model(desc), quat)
            pm.effortLimit = np.array(lim, dtype=float)
            if pm.nq != pm.nv:
                raise SceneError(f"robots: {desc.name} has joints with nq != nv (continuous joints); "
                                 "the scene takes revolute and prismatic joints")
            j1 = m.joint(f"{name}/{arm.joints[0]}")
            self.arms.append(ArmModel(
                name=name, base=np.array(base, dtype=float), model=pm, data=pm.createData(),
                frame=pm.getFrameId(library.FLANGE), qadr=int(j1.qposadr[0]), dadr=int(j1.dofadr[0]),
                torque_limit=np.array(lim, dtype=float),
                q_low=pm.lowerPositionLimit.copy(), q_high=pm.upperPositionLimit.copy(), robot=desc.name,
                q_pref=None if q_pref is None else np.array(q_pref, dtype=float), flange_body=arm.flange_body,
                base_quat=tuple(quat)))
        rod_joint = m.joint("rod_free")
        self.rod_qadr = int(rod_joint.qposadr[0])
        self.rod_dadr = int(rod_joint.dofadr[0])
        self.rod_body = m.body("rod").id
        self.flange_bodies = [m.body(f"{a.name}/{a.flange_body}").id for a in self.arms]
        self.link7 = self.flange_bodies  # the paper layout's name for them
        self.weld = [m.equality(f"grasp{i + 1}").id for i in range(len(self.arms))]
        self.rod_mass = float(m.body_mass[self.rod_body])
        self.rod_inertia = np.array(m.body_inertia[self.rod_body])
        self.q_start = None
        if self.cfg.q is not None:  # given: the posture at start and goal (the object held still)
            self.q_start = [np.array(q, dtype=float) for q in self.cfg.q]
            cache = self.__dict__.setdefault("_configurations", {})
            for com in (self.cfg.com_start, self.cfg.com_goal):
                cache[tuple(float(x) for x in com)] = [q.copy() for q in self.q_start]
        elif layout.placed_by_rule:
            self._place()

    def _place(self):
        """Nominal postures for the rule-placed arms, then IK at start and goal with the margin checked."""
        targets = self.grasp_targets(0.5 * (np.asarray(self.cfg.com_start, float)
                                            + np.asarray(self.cfg.com_goal, float)))
        for arm, (p, r) in zip(self.arms, targets):
            if arm.q_pref is None:
                arm.q_pref = nominal_posture(arm, p, r)
        try:
            self.q_start = self.configuration(self.cfg.com_start)
            q_goal = self.configuration(self.cfg.com_goal)
        except RuntimeError as exc:
            raise SceneError(f"robots: {exc}") from None
        for which, qs in (("start", self.q_start), ("goal", q_goal)):
            for arm, q in zip(self.arms, qs):
                margin = float(np.min(np.minimum(q - arm.q_low, arm.q_high - q)))
                if margin < MIN_MARGIN:
                    raise SceneError(f"robots: {arm.robot} as {arm.name} is {margin:.3f} rad from a joint limit "
                                     f"at the {which} pose (at least {MIN_MARGIN} rad needed)")

    # -- kinematics ----------------------------------------------------------

    def grasp_targets(self, com) -> list[tuple[np.ndarray, np.ndarray]]:
        """World pose (position, rotation) of each flange for a rod COM at ``com`` (identity orientation)."""
        com = np.asarray(com, dtype=float)
        if not self.layout.placed_by_rule:
            return [(com + r, GRASP_ROTATION) for r in self.cfg.grasp_points()]
        return [(com + r, sim_robots.grasp_rotation(a.robot, com + r - a.base))
                for r, a in zip(self.cfg.grasp_points(), self.arms)]

    def flange_pose(self, arm: ArmModel, q) -> pin.SE3:
        pin.framesForwardKinematics(arm.model, arm.data, np.asarray(q, dtype=float))
        p = arm.data.oMf[arm.frame]
        return pin.SE3(p.rotation, p.translation + arm.base)

    def ik(self, arm: ArmModel, position, rotation, q0=None, iters=2000) -> np.ndarray:
        """Damped least-squares IK for the flange pose, with a null-space pull to the arm's posture."""
        q_pref = Q_PREFERRED if arm.q_pref is None else arm.q_pref
        q, err = solve_ik(arm.model, arm.data, arm.frame, arm.base, position, rotation, q_pref, q_low=arm.q_low,
                          q_high=arm.q_high, q0=q0, iters=iters, tol=RULE_IK_TOL if self.layout.placed_by_rule else 1e-12)
        if err > 1e-9:
            raise RuntimeError(f"IK for {arm.name} ({arm.robot}) did not converge (error {err:.2e})")
        return q

    def configuration(self, com) -> list[np.ndarray]:
        """Joint positions of every arm holding the object with its COM at ``com`` (the IK is
        deterministic: each COM is solved once per scene)."""
        key = tuple(float(x) for x in np.asarray(com, dtype=float))
        cache = self.__dict__.setdefault("_configurations", {})
        if key not in cache:
            cache[key] = [self.ik(arm, p, r) for arm, (p, r) in zip(self.arms, self.grasp_targets(com))]
        return [q.copy() for q in cache[key]]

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
            d.qpos[arm.qadr : arm.qadr + len(q)] = q
        d.qpos[self.rod_qadr : self.rod_qadr + 3] = self.cfg.com_start
        d.qpos[self.rod_qadr + 3 : self.rod_qadr + 7] = [1, 0, 0, 0]
        mujoco.mj_kinematics(m, d)
        for i in range(len(self.weld)):
            self.weld_here(i)
        mujoco.mj_forward(m, d)
        return d

    def weld_here(self, i: int) -> None:
        """Set weld i's data to the present relative pose of arm i's flange body and the rod (kinematics
        current): anchor (the grasp point, rod frame), the anchor's pose in the flange body, torquescale."""
        m, d = self.model, self.data
        eq, body = self.weld[i], self.flange_bodies[i]
        anchor = self.cfg.grasp_points()[i]
        anchor_world = d.xpos[self.rod_body] + d.xmat[self.rod_body].reshape(3, 3) @ anchor
        r1 = d.xmat[body].reshape(3, 3)
        q1inv = np.zeros(4)
        mujoco.mju_negQuat(q1inv, d.xquat[body])
        relquat = np.zeros(4)
        mujoco.mju_mulQuat(relquat, q1inv, d.xquat[self.rod_body])
        m.eq_data[eq, 0:3] = anchor
        m.eq_data[eq, 3:6] = r1.T @ (anchor_world - d.xpos[body])
        m.eq_data[eq, 6:10] = relquat
        m.eq_data[eq, 10] = 1.0  # torquescale

    def weld_error(self) -> float:
        """Largest weld constraint violation at the current state [m or rad]."""
        d = self.data
        rows = d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        return float(np.max(np.abs(d.efc_pos[: d.nefc][rows]))) if np.any(rows) else 0.0


def _place_arm(cfg: SceneConfig, name: str, desc, r, mid) -> tuple[np.ndarray, float, np.ndarray]:
    """(base [m], yaw [rad], nominal posture [rad]) of one rule-placed arm: the first of
    BASE_REACH_FRACTIONS at which the nominal posture exists and the start and goal poses keep
    MIN_MARGIN from every joint limit (the rule in the module docstring)."""
    shoulder, reach = sim_robots.reach(desc)
    try:
        _, yaw = placement.suggested_base(mid + r, mid, shoulder, reach, BASE_REACH_FRACTIONS[0])
    except placement.NoOutwardSide as exc:
        raise SceneError(f"grasps: {exc}") from None
    model = _yawed(library.pinocchio_model(desc), yaw)
    first = None
    for fraction in BASE_REACH_FRACTIONS:
        base, _ = placement.suggested_base(mid + r, mid, shoulder, reach, fraction)
        arm = ArmModel(name=name, base=base, model=model, data=model.createData(),
                       frame=model.getFrameId(library.FLANGE), qadr=0, dadr=0, torque_limit=np.zeros(model.nv),
                       q_low=model.lowerPositionLimit.copy(), q_high=model.upperPositionLimit.copy(), robot=desc.name)
        try:
            c = mid + r
            arm.q_pref = nominal_posture(arm, c, sim_robots.grasp_rotation(desc.name, c - base))
            for com in (cfg.com_start, cfg.com_goal):
                p = np.asarray(com, float) + r
                q, err = solve_ik(model, arm.data, arm.frame, base, p, sim_robots.grasp_rotation(desc.name, p - base),
                                  arm.q_pref, q_low=arm.q_low, q_high=arm.q_high, tol=RULE_IK_TOL)
                margin = float(np.min(np.minimum(q - arm.q_low, arm.q_high - q)))
                if err > 1e-9:
                    raise SceneError(f"robots: {desc.name} as {name} cannot reach its grasp at "
                                     f"{np.round(p, 3).tolist()} m (IK error {err:.2e})")
                if margin < MIN_MARGIN:
                    raise SceneError(f"robots: {desc.name} as {name} is {margin:.3f} rad from a joint limit at "
                                     f"{np.round(p, 3).tolist()} m (at least {MIN_MARGIN} rad needed)")
            return base, yaw, arm.q_pref
        except SceneError as exc:
            first = first or exc
    raise first


def _yawed(model: pin.Model, yaw: float) -> pin.Model:
    """A copy of ``model`` on a base turned by ``yaw`` about z (``_turned``)."""
    return _turned(model, placement.yaw_quaternion(yaw))


def _turned(model: pin.Model, quat) -> pin.Model:
    """A copy of ``model`` on a base turned by ``quat`` (w, x, y, z): the placements of the joints and
    frames fixed to the universe are premultiplied (the universe stays the world: gravity unchanged)."""
    m = pin.Model(model)
    w, x, y, z = (float(v) for v in quat)
    if abs(w) >= 1.0 - 1e-15 and x == y == z == 0.0:
        return m
    turn = pin.SE3(pin.Quaternion(w, x, y, z).normalized().matrix(), np.zeros(3))
    for j in range(1, m.njoints):
        if m.parents[j] == 0:
            m.jointPlacements[j] = turn * m.jointPlacements[j]
    for i in range(len(m.frames)):
        f = m.frames[i]
        if f.parentJoint == 0 and i > 0:
            f.placement = turn * f.placement
            m.frames[i] = f
    return m


def _turn_to(arm: ArmModel, q: np.ndarray, point) -> np.ndarray:
    """``q`` with joint 1 turned so that the flange's azimuth about the base is the point's, when
    joint 1 turns about the base's vertical (every bundled arm); unchanged otherwise."""
    m, d = arm.model, arm.data
    q = np.array(q, dtype=float)
    jac = pin.computeJointJacobians(m, d, q)
    if m.joints[1].nv != 1 or abs(abs(jac[5, 0]) - 1.0) > 1e-9:
        return q
    pin.updateFramePlacements(m, d)
    f = d.oMf[arm.frame].translation
    axis_xy = d.oMi[1].translation[:2]
    rel = np.asarray(point, float)[:2] - arm.base[:2] - axis_xy
    turn = np.sign(jac[5, 0]) * (np.arctan2(rel[1], rel[0]) - np.arctan2(f[1] - axis_xy[1], f[0] - axis_xy[0]))
    q1 = (q[0] + turn + np.pi) % (2 * np.pi) - np.pi
    for cand in (q1, q1 + 2 * np.pi, q1 - 2 * np.pi):
        if arm.q_low[0] <= cand <= arm.q_high[0]:
            q[0] = cand
            return q
    q[0] = np.clip(q1, arm.q_low[0], arm.q_high[0])
    return q


N_SEEDS = 24


def nominal_posture(arm: ArmModel, position, rotation) -> np.ndarray:
    """The arm's nominal posture: its IK solution for a flange pose (the trajectory's midpoint).

    A robot listed in ``coopload.sim.robots.NOMINAL`` starts the IK from that posture with joint 1 turned
    toward the pose; others (and a listed one whose IK fails) take, among IK solutions from the
    neutral and mid-range configurations and N_SEEDS seeded random ones, the one farthest from
    its joint limits (least margin, normalised by each joint's range).
    """
    lo, hi = sim_robots._limits(arm.model)
    nominal = sim_robots.NOMINAL.get(arm.robot)
    seeds = []
    span = hi - lo

    def best_of(seeds, iters):
        best, score = None, -np.inf
        for s0 in seeds:
            q, err = solve_ik(arm.model, arm.data, arm.frame, arm.base, position, rotation, s0, q_low=arm.q_low,
                              q_high=arm.q_high, iters=iters, tol=RULE_IK_TOL)
            sc = float(np.min(np.minimum(q - lo, hi - q) / span))
            if err < 1e-9 and sc > score:
                best, score = q, sc
        return best, score

    if nominal is not None and len(nominal) == arm.model.nv:
        nominal = np.clip(nominal, arm.q_low, arm.q_high)
        turned = _turn_to(arm, nominal, position)
        # the wrist roll (last joint) may undo joint 1's turn about the downward flange axis
        seeds = [turned]
        for sign in (1.0, -1.0):
            s1 = turned.copy()
            s1[-1] = np.clip(s1[-1] + sign * (turned[0] - nominal[0]), arm.q_low[-1], arm.q_high[-1])
            seeds.append(s1)
        best, score = best_of(seeds, 2000)
        if best is not None and score * float(np.min(span)) >= MIN_MARGIN:
            return best
    rng = np.random.default_rng(0)
    seeds = [np.clip(pin.neutral(arm.model), lo, hi), 0.5 * (lo + hi)]
    seeds += [rng.uniform(lo, hi) for _ in range(N_SEEDS)]
    best, score = best_of([_turn_to(arm, s0, position) for s0 in seeds], 400)
    if best is None:
        raise SceneError(f"robots: {arm.robot} as {arm.name} cannot reach its grasp at "
                         f"{np.round(np.asarray(position), 3).tolist()} m from its base at "
                         f"{np.round(arm.base, 3).tolist()} m")
    return best
