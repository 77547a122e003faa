"""The ``squeeze`` scenario (issue 12): two iiwa14 arms hold a box between flat pads, by friction alone.

The scene is coopload/sim/scene.py's dual-iiwa14 scene (its builder, its arms, its IK) with
three changes made on its ``MjSpec`` before compiling: the grasp welds are gone;
each flange carries a flat rectangular pad (a box geom on link7 whose outer face
is the flange plane, so the flange frame is the pad's centre: the grasp point);
the rod is a box held between the pads. Only pad-box (and box-floor) contacts
exist. World axes: z up; the box's x axis joins the pads.

Layout: arm-1's flange points +x (world) at the box's -x face, arm-2's points -x
at its +x face; each flange's x axis is world +z. The contact spec of pad i
(object axes) is normal = +-x (from the pad into the box), tangent = +z (the
contact frame's x: the pad's long side, vertical), so y = normal x tangent;
``half_size`` = the pad's half extents along (tangent, y); ``mu`` = the geoms'
sliding friction. ``SqueezeScene.contact_specs`` builds them from the same
numbers the MJCF is built from.

Contact settings (``ContactSettings``; why each): elliptic cone (the friction
limit |f_t| <= mu f_n on a circle: inside the allocator's pyramid, equal to it
along the pad's axes, where the loads act); condim 4 (torsional friction about
the normal, so a pad resists yaw even with one contact point); Newton solver,
high iteration count and a tolerance near machine precision (the contact forces
converge every step); impratio > 1 (friction rows stiffer than the normal rows:
less creep under a tangential load); stiff, hard contacts (solref time constant
2 dt, the smallest MuJoCo integrates stably, as the welds; solimp impedance
0.99-0.9999); no margin (a margin moves the contact's rest distance off the face);
and noslip iterations, MuJoCo's post-pass that removes the residual slip of
sticking contacts. The pads start ``preload_depth`` into the box, so that both
touch at t = 0. The creep that remains is measured by the ``rest`` run (no push)
and stated in the README.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from typing import ClassVar

import mujoco
import numpy as np

from coopload.core.contact import ROW_LABELS, ContactSpec, cone_matrix

from coopload.sim.scenario import RunSpec, Scenario
from coopload.sim.scene import Scene, SceneConfig
from coopload.sim.simulation import Simulation

# flange axes in the world (columns x, y, z): arm-1's z = +x, arm-2's z = -x; both x = +z (up)
PAD_ROTATIONS = (np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]),
                 np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
# collision bits: pads touch the box, the box touches the floor; nothing else collides
_PAD_BITS, _BOX_BITS, _FLOOR_BITS = (2, 1), (1 | 4, 2), (0, 4)  # (contype, conaffinity)
_CONTACT_TYPE = int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS)  # contact rows are this type and above


@dataclass(frozen=True)
class ContactSettings:
    """MuJoCo's contact model for the pads (see the module docstring for why each)."""

    cone: str = "elliptic"  # "elliptic" or "pyramidal"
    condim: int = 4  # normal, 2 tangential, torsional
    impratio: float = 10.0
    torsional_friction: float = 0.01  # [m]: torsion limit = this x normal force, per contact point
    solref: tuple = (0.002, 1.0)  # time constant [s] (2 dt, as the welds), damping ratio
    solimp: tuple = (0.99, 0.9999, 0.001, 0.5, 2.0)
    preload_depth: float = 3e-5  # [m] the pads start this far into the box's faces (in contact at t = 0)
    iterations: int = 100
    ls_iterations: int = 50
    tolerance: float = 1e-12
    noslip_iterations: int = 20
    noslip_tolerance: float = 1e-12

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()} | {"solver": "Newton"}


@dataclass
class SqueezeConfig(SceneConfig):
    """The scene (SI units): the box replaces the rod (``rod_size``, ``rod_density``); pads and friction.

    The grasp points sit on the box's x faces (``grasp_offset`` = half the box's x size).
    """

    rod_size: tuple = (0.15, 0.2, 0.2)  # the box [m]
    rod_density: float = 250.0  # [kg/m^3]: 1.5 kg
    grasp_offset: float = 0.075
    # held still: start = goal, so the controller's null-space posture pull is zero from t = 0 (it is not
    # dynamically consistent: while q differs from the posture it accelerates the flanges, which pads feel)
    com_start: tuple = (0.0, 0.5, 0.2)
    com_goal: tuple = (0.0, 0.5, 0.2)
    mu: float = 0.6  # sliding friction, pads and box
    pad_half_size: tuple = (0.06, 0.05)  # [m] along (tangent = world z, y); the pad's face
    pad_thickness: float = 0.01  # [m], behind the flange plane
    min_normal_force: float = 20.0  # [N] per pad, given to the allocator
    contact: ContactSettings = field(default_factory=ContactSettings)

    def __post_init__(self):
        if hasattr(super(), "__post_init__"):
            super().__post_init__()
        if abs(self.grasp_offset - self.rod_size[0] / 2) > 1e-12:
            raise ValueError("grasp_offset: must be half the box's x size (the pads touch its x faces)")


def _squeeze_spec(spec: mujoco.MjSpec, cfg: SqueezeConfig, arms) -> mujoco.MjSpec:
    """coopload/sim/scene.py's spec, turned into the squeeze scene (in place; returned); arms: Scene.arms."""
    c = cfg.contact
    for eq in list(spec.equalities):
        spec.delete(eq)
    opt = spec.option
    opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC if c.cone == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.impratio = c.impratio
    opt.iterations, opt.ls_iterations, opt.tolerance = c.iterations, c.ls_iterations, c.tolerance
    opt.noslip_iterations, opt.noslip_tolerance = c.noslip_iterations, c.noslip_tolerance
    friction = [cfg.mu, c.torsional_friction, 0.0]
    common = dict(condim=c.condim, friction=friction, solref=list(c.solref), solimp=list(c.solimp),
                  margin=0.0, gap=0.0)
    for g in spec.geoms:
        if g.type == mujoco.mjtGeom.mjGEOM_PLANE:
            g.contype, g.conaffinity = _FLOOR_BITS
            g.condim = 3
        elif g.parent.name == "rod":
            g.contype, g.conaffinity = _BOX_BITS
            g.rgba = [0.8, 0.62, 0.38, 1.0]
            for k, v in common.items():
                setattr(g, k, v)
    hx, hy = cfg.pad_half_size
    t = cfg.pad_thickness
    for arm in arms:
        body = spec.body(f"{arm.name}/{getattr(arm, 'flange_body', 'link7')}")
        site = spec.site(f"{arm.name}/flange")
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, np.asarray(site.quat, dtype=float))
        centre = np.asarray(site.pos, dtype=float) - rot.reshape(3, 3)[:, 2] * t / 2  # face on the flange plane
        # the body keeps its own inertial: the pad adds no mass (Pinocchio's model stays exact)
        body.add_geom(name=f"{arm.name}/pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, t / 2],
                      pos=centre.tolist(), quat=list(site.quat), rgba=[0.15, 0.15, 0.15, 1.0],
                      contype=_PAD_BITS[0], conaffinity=_PAD_BITS[1], **common)
    return spec


def pad_specs(cfg: SqueezeConfig) -> list[ContactSpec]:
    """Each pad's contact spec (object axes), from the numbers the MJCF is built from (module docstring)."""
    out = []
    for i, r in enumerate(cfg.grasp_points()):
        normal = -np.sign(r[0]) * np.array([1.0, 0.0, 0.0])  # from the pad into the box
        out.append(ContactSpec(normal=normal, tangent=np.array([0.0, 0.0, 1.0]), mu=cfg.mu,
                               half_size=tuple(cfg.pad_half_size), min_normal_force=cfg.min_normal_force,
                               where=f"arms[{i}].contact"))
    return out


class SqueezeScene(Scene):
    """The squeeze scene: ``Scene``'s arms, IK and state with the pads and the box (module docstring)."""

    def __init__(self, cfg: SqueezeConfig | None = None):
        cfg = cfg or SqueezeConfig()
        super().__init__(cfg)
        # Scene compiled its own (welded) spec: rebuild from it with pads, box and contacts
        self.spec = _squeeze_spec(self.spec, cfg, self.arms)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.weld = []
        if len(self.arms) != 2:
            raise ValueError("robots: the squeeze scene holds the box between two pads (two arms)")
        if any(not b.explicitinertial for b in (self.spec.body(f"{a.name}/{getattr(a, 'flange_body', 'link7')}")
                                                 for a in self.arms)):
            raise ValueError("robots: a pad's body must have its own inertial (the pad adds no mass)")
        self.pads = [m.geom(f"{a.name}/pad").id for a in self.arms]
        self.box_geom = int(np.flatnonzero(m.geom_bodyid == self.rod_body)[0])
        self.rod_mass = float(m.body_mass[self.rod_body])
        self.rod_inertia = np.array(m.body_inertia[self.rod_body])

    def grasp_targets(self, com) -> list[tuple[np.ndarray, np.ndarray]]:
        """World pose (position, rotation) of each flange = pad centre for a box COM at ``com``."""
        com = np.asarray(com, dtype=float)
        depth = self.cfg.contact.preload_depth
        return [(com + r - depth * np.sign(r[0]) * np.array([1.0, 0.0, 0.0]), rot)
                for r, rot in zip(self.cfg.grasp_points(), PAD_ROTATIONS)]

    def contact_specs(self) -> list[ContactSpec]:
        """Each pad's contact spec (object axes), for the allocator (``pad_specs``)."""
        return pad_specs(self.cfg)

    def pad_geometry(self) -> list["PadGeometry"]:
        """Each pad's face as MuJoCo has it after compiling, in the box's frame at the start pose (for checks)."""
        m, d = self.model, self.data
        self.reset()
        rb = self.rod_body
        rot_b, pos_b = d.xmat[rb].reshape(3, 3), d.xpos[rb]
        out = []
        for g in self.pads:
            rg = d.geom_xmat[g].reshape(3, 3)
            size = m.geom_size[g]
            face = d.geom_xpos[g] + rg[:, 2] * size[2]  # the +z face of the pad box
            out.append(PadGeometry(rot_b.T @ (face - pos_b), rot_b.T @ rg[:, 2],
                                   np.array([rot_b.T @ rg[:, 0], rot_b.T @ rg[:, 1]]), np.array(size[:2]),
                                   float(m.geom_friction[g, 0]), float(m.geom_friction[self.box_geom, 0]),
                                   int(m.geom_condim[g])))
        return out


@dataclass
class PadGeometry:
    """One pad's face in the box frame (compiled model, start pose).

    centre (3,) [m]; normal (3,): the face's outward normal (into the box); axes (2, 3): the
    pad's x and y edges; half_size (2,) [m]; mu, box_mu: the pad's and the box's sliding
    friction; condim: the pad's contact dimension.
    """

    centre: np.ndarray
    normal: np.ndarray
    axes: np.ndarray
    half_size: np.ndarray
    mu: float
    box_mu: float
    condim: int


class ContactProbe:
    """Per tick (after mj_step2), what each pad's contacts apply to the box, and the poses for the slip.

    ``read(out)`` writes (K, 6) into ``out`` in the weld probe's format (coopload/sim/weld.py):
    row i is pad i's force on the box (world axes) and its torque about the box's COM
    (object axes), J^T f over that pad's contact rows of efc_J / efc_force, read on
    the box's free joint. It also keeps the box pose and each flange position.
    """

    def __init__(self, scene: SqueezeScene, n_ticks: int):
        m, d = scene.model, scene.data
        if mujoco.mj_isSparse(m):
            raise ValueError("ContactProbe reads a dense efc_J")
        self.m, self.d = m, d
        self.pads = list(scene.pads)
        self.rod = slice(scene.rod_dadr, scene.rod_dadr + 6)
        self.rb = scene.rod_body
        self.sites = [m.site(f"{a.name}/flange").id for a in scene.arms]
        self.k = 0
        self.box_pos = np.zeros((n_ticks, 3))
        self.box_rot = np.zeros((n_ticks, 3, 3))
        self.pad_pos = np.zeros((n_ticks, len(self.pads), 3))
        self.n_contacts = np.zeros((n_ticks, len(self.pads)), dtype=np.int16)

    def read(self, out: np.ndarray) -> None:
        d, k = self.d, self.k
        out[...] = 0.0
        nefc = d.nefc
        if d.ncon and nefc:
            nv = self.m.nv
            # contact rows (frictionless, pyramidal, elliptic: the last constraint types)
            rows = np.flatnonzero(d.efc_type[:nefc] >= _CONTACT_TYPE)
            geom = d.contact.geom
            pad_of = np.where(np.any(geom == self.pads[0], axis=1), 0,
                              np.where(np.any(geom == self.pads[1], axis=1), 1, -1))
            self.n_contacts[k] = np.bincount(pad_of[pad_of >= 0], minlength=2)
            which = pad_of[d.efc_id[rows]]
            force, jac = d.efc_force[rows], d.efc_J[: nefc * nv].reshape(nefc, nv)[rows, self.rod]
            for i in (0, 1):
                sel = which == i
                out[i] = force[sel] @ jac[sel]
        self.box_pos[k] = d.xpos[self.rb]
        self.box_rot[k] = d.xmat[self.rb].reshape(3, 3)
        self.pad_pos[k] = d.site_xpos[self.sites]
        self.k = k + 1

    __call__ = read

    def check_rows(self):
        """Nothing to check: the rows are found by type every tick (the weld probe's hook)."""


def pad_in_box(probe: ContactProbe) -> np.ndarray:
    """Each pad centre in the box frame per tick, (n, K, 3) [m]."""
    n = probe.k
    rel = probe.pad_pos[:n] - probe.box_pos[:n, None, :]
    return np.einsum("nba,nkb->nka", probe.box_rot[:n], rel)


def slip(specs, pad_box: np.ndarray, k0: int, k1: int) -> np.ndarray:
    """Each pad's tangential displacement relative to the box over ticks [k0, k1), (k1 - k0, K) [mm].

    pad_box (n, K, 3): the pad centres in the box frame (``pad_in_box``) [m]. The displacement
    from tick k0, projected on the pad's contact plane (perpendicular to its normal, object axes).
    """
    p = pad_box[k0:k1]
    out = np.zeros((len(p), len(specs)))
    if not len(p):
        return out
    for i, s in enumerate(specs):
        dp = p[:, i] - p[0, i]
        dp -= np.outer(dp @ s.normal, s.normal)
        out[:, i] = 1e3 * np.linalg.norm(dp, axis=1)
    return out


def contact_wrenches(specs, wrenches: np.ndarray, rots: np.ndarray) -> np.ndarray:
    """w_c per tick and pad, (n, K, 6) contact axes [N, N*m], from the grasp wrenches (n, K, 6) world axes.

    rots (n, 3, 3): object to world.
    """
    out = np.zeros_like(wrenches)
    for i, s in enumerate(specs):
        rc = rots @ s.frame  # (n, 3, 3) contact to world
        out[:, i, :3] = np.einsum("nba,nb->na", rc, wrenches[:, i, :3])
        out[:, i, 3:] = np.einsum("nba,nb->na", rc, wrenches[:, i, 3:])
    return out


def cone_margins(specs, w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(margin (n, K), the binding row's index (n, K)): the smallest slack over each pad's 17 cone rows
    [N or N*m, as the row reads]; negative outside the cone. Row names: allocator.contact.ROW_LABELS."""
    n, k = w_c.shape[:2]
    margin, row = np.zeros((n, k)), np.zeros((n, k), dtype=int)
    for i, s in enumerate(specs):
        a, lower, upper = cone_matrix(s)
        value = w_c[:, i] @ a.T
        sl = np.where(np.isfinite(upper), upper - value, value - lower)  # as allocator.contact.cone_slacks
        row[:, i] = np.argmin(sl, axis=1)
        margin[:, i] = sl[np.arange(n), row[:, i]]
    return margin, row


# -- the scenario ------------------------------------------------------------------------------------

@dataclass
class SqueezeSeries:
    """Per-tick contact series of one squeeze run (tick k at t = k dt; K pads).

    pad_in_box (n, K, 3): each pad centre in the box frame [m]; slip (n, K): its tangential
    displacement from the push's start, in the pad's contact plane [mm] (0 before the push);
    measured (n, K, 6): MuJoCo's contact wrench of each pad on the box, contact axes
    [N, N*m]; commanded (n, K, 6): the allocator's w_c = blockdiag(Rc^T, Rc^T)(F_i + F_i^ext);
    margin_measured, margin_commanded (n, K): their smallest slack to the cone [N or N*m];
    row_measured, row_commanded (n, K): that row's index in allocator.contact.ROW_LABELS;
    n_contacts (n, K): MuJoCo's contact points per pad; box_rot (n, 3, 3): object to world.
    """

    pad_in_box: np.ndarray
    slip: np.ndarray
    measured: np.ndarray
    commanded: np.ndarray
    margin_measured: np.ndarray
    margin_commanded: np.ndarray
    row_measured: np.ndarray
    row_commanded: np.ndarray
    n_contacts: np.ndarray
    box_rot: np.ndarray


class SqueezeSimulation(Simulation):
    """One squeeze run: ``Simulation.execute`` (the one loop) on the squeeze scene, with the
    contact probe as its grasp reader and a recorder of what the allocator commands as its allocation
    step; ``series`` (a SqueezeSeries) after ``execute``."""

    def __init__(self, scenario: "SqueezeScenario", run: RunSpec, solver: str = "daqp",
                 scene: SqueezeScene | None = None, compiled: bool | None = None):
        if scene is None:
            scene = SqueezeScene(scenario.scene_config())
        super().__init__(scenario, run, solver=solver, scene=scene, compiled=compiled)
        self.specs = self.scene.contact_specs()
        self.series: SqueezeSeries | None = None
        self._probe = None
        self._commanded: list = []

    def grasp_reader(self, n_ticks: int):
        self._probe = ContactProbe(self.scene, n_ticks)
        return self._probe

    def allocation_step(self):
        return self._record

    def _record(self, ctrl, t, f_o, grasps, f_ext, rot):
        """The controller's own allocation, recording what it commands (F_i + F_i^ext), per tick."""
        res = ctrl.allocate(f_o, grasps, f_ext, rot)
        self._commanded.append(res.wrenches + f_ext)
        return res, f_ext

    def execute(self, duration: float | None = None, progress=None, render=None):
        self._commanded = commanded = []
        r = super().execute(duration, progress, render)
        p = self._probe
        n = len(r.t)
        dt = self.scene.model.opt.timestep
        k0 = min(int(round(self.scenario.push_start / dt)), n)
        pib = pad_in_box(p)
        s = np.zeros((n, len(self.specs)))
        s[k0:] = slip(self.specs, pib, k0, n)
        rots = p.box_rot[:n]
        meas = contact_wrenches(self.specs, r.weld_wrench, rots)
        cmd = contact_wrenches(self.specs, np.array(commanded).reshape(n, len(self.specs), 6), rots)
        mm, rm = cone_margins(self.specs, meas)
        mc, rc = cone_margins(self.specs, cmd)
        self.series = SqueezeSeries(pib, s, meas, cmd, mm, mc, rm, rc, p.n_contacts[:n].copy(), rots)
        return r


REST, ANALYTIC, QP = "rest", "analytic", "qp"


@dataclass
class SqueezeScenario(Scenario):
    """``paper``'s push on the squeeze scene. Runs: ``rest`` (the QP with no push: MuJoCo's own creep),
    ``analytic`` (the paper's allocation on the rest grip, alpha = 1) and ``qp``."""

    squeeze_config: SqueezeConfig = field(default_factory=SqueezeConfig)
    own_scene: ClassVar[bool] = True

    def scene_config(self) -> SqueezeConfig:
        return replace(self.squeeze_config, torque_limits=self.torque_limits)

    def simulation(self, run: RunSpec, solver: str = "daqp", **kw) -> SqueezeSimulation:
        sc = replace(self, push_force=(0.0, 0.0, 0.0)) if run.name == REST else self
        return SqueezeSimulation(sc, run, solver=solver, **kw)

    def params(self, scene_cfg) -> dict:
        cfg = self.squeeze_config
        out = super().params(cfg)
        out["rod"]["what"] = "the box held between the pads"
        out["squeeze"] = {
            "runs_without_push": [REST], "mu": cfg.mu, "pad_half_size_m": list(cfg.pad_half_size),
            "pad_thickness_m": cfg.pad_thickness, "min_normal_force_N": cfg.min_normal_force,
            "rest_grip_normal_force_N": cfg.rod_mass * 9.81 / (2 * cfg.mu),
            "contact_settings": cfg.contact.as_dict(),
            "contact_specs": [{"normal": s.normal.tolist(), "tangent": s.tangent.tolist(), "mu": s.mu,
                               "half_size": list(s.half_size), "min_normal_force": s.min_normal_force,
                               "frame": "object axes"} for s in pad_specs(cfg)],
        }
        return out

    def report(self, sims: list, results: list, out: str) -> tuple[dict, dict]:
        metrics = {r.spec.name: squeeze_metrics(self, s.series, r) for s, r in zip(sims, results)}
        from coopload.sim.squeeze_plots import squeeze_normal, squeeze_slip
        figs = {"slip": squeeze_slip(self, sims, results, os.path.join(out, "slip.png")),
                "normal_forces": squeeze_normal(self, sims, results, os.path.join(out, "normal.png"))}
        return {"squeeze": metrics}, figs


def squeeze_metrics(sc: SqueezeScenario, s: SqueezeSeries, r) -> dict:
    """Slip, box pose error (|position error| [m], |rotation-vector error| [rad]) and the cone, over
    the push window [push_start, push_end); the creep before the push over [SETTLE_S, push_start)."""
    t = r.t
    dt = t[1] - t[0]
    win = (t >= sc.push_start) & (t < sc.push_end)
    e = r.error[win]  # the whole push window: the slip starts with the push
    rest = (t >= SETTLE_S) & (t < sc.push_start)  # held still, before the push
    k0, k1 = int(round(SETTLE_S / dt)), min(int(round(sc.push_start / dt)), len(t))
    specs = pad_specs(sc.squeeze_config)
    creep_before = np.max(slip(specs, s.pad_in_box, k0, k1), axis=0).tolist() if k1 - k0 > 1 else None
    names = ("arm1", "arm2")
    inside_m = s.margin_measured[win] >= -CONE_TOL_N
    inside_c = s.margin_commanded[win] >= -CONE_TOL_N
    return {
        "slip_mm": {"max": {a: float(np.max(s.slip[win, i])) if win.any() else 0.0 for i, a in enumerate(names)},
                    "at_push_end": {a: float(s.slip[win, i][-1]) if win.any() else 0.0
                                    for i, a in enumerate(names)},
                    "window_s": [sc.push_start, sc.push_end],
                    # to the run's end: the push's release (its step back to the rest grip) included
                    "max_to_end": {a: float(np.max(s.slip[:, i])) for i, a in enumerate(names)}},
        "creep_before_push_mm": ({a: c for a, c in zip(names, creep_before)} if creep_before else None),
        "creep_window_s": [SETTLE_S, sc.push_start],
        "box_max_abs_error": {"position_m": float(np.max(np.linalg.norm(e[:, :3], axis=1))) if len(e) else 0.0,
                              "rotation_rad": float(np.max(np.linalg.norm(e[:, 3:], axis=1))) if len(e) else 0.0},
        "ticks_in_window": int(win.sum()),
        "measured_inside_cone_ticks": {a: int(inside_m[:, i].sum()) for i, a in enumerate(names)},
        "commanded_inside_cone_ticks": {a: int(inside_c[:, i].sum()) for i, a in enumerate(names)},
        "min_margin_measured": {a: _margin_entry(s.margin_measured[win, i], s.row_measured[win, i])
                                for i, a in enumerate(names)},
        "min_margin_commanded": {a: _margin_entry(s.margin_commanded[win, i], s.row_commanded[win, i])
                                 for i, a in enumerate(names)},
        "normal_force_N": {a: {"min": float(np.min(s.measured[win, i, 2])) if win.any() else None,
                               "max": float(np.max(s.measured[win, i, 2])) if win.any() else None,
                               "min_before_push": float(np.min(s.measured[rest, i, 2])) if rest.any() else None}
                           for i, a in enumerate(names)},
        "cone_tolerance_N": CONE_TOL_N,
    }


CONE_TOL_N = 1e-3  # a contact wrench is inside its cone when its margin is >= -this [N or N*m]
SETTLE_S = 1.0  # [s] the start's preload has relaxed by then: the creep before the push is measured from here


def _margin_entry(m: np.ndarray, rows: np.ndarray) -> dict:
    if not len(m):
        return {"value": None, "row": None}
    k = int(np.argmin(m))
    return {"value": float(m[k]), "row": ROW_LABELS[int(rows[k])]}


def scenario() -> SqueezeScenario:
    cfg = SqueezeConfig()
    return SqueezeScenario(
        "squeeze", "two pads hold a box by friction (no welds); 25 N +z at arm-1's pad, t = 35-90 s, told to "
        "the controller; rest = no push, analytic = the paper's allocation on the rest grip, qp = the cone "
        "rows in the QP.", [RunSpec(REST, "qp"), RunSpec(ANALYTIC, "analytic", 1.0), RunSpec(QP, "qp")],
        torque_limits=cfg.torque_limits, squeeze_config=cfg)
