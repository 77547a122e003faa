"""The scene's renders (coopload/sim/scene.py's cameras and floor, coopload/sim/render.py): framed on the
object and the arms, a floor grid, a side view that differs from the front one."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from coopload.sim.render import RenderUnavailable, make_renderer  # noqa: E402
from coopload.sim.scene import Scene, SceneConfig  # noqa: E402


def _views(scene):
    scene.reset()
    mujoco.mj_forward(scene.model, scene.data)
    try:
        r = make_renderer(scene.model, 240, 320, shadowsize=512)
    except RenderUnavailable as exc:
        pytest.skip(f"no offscreen GL: {exc}")
    out = {}
    for cam in ("front", "side"):
        r.update_scene(scene.data, camera=cam)
        out[cam] = r.render().astype(float)
    r.close()
    return out


def _projects(model, data, cam: str, point) -> tuple[float, float]:
    """Where a world point falls in camera ``cam``'s image, as fractions of width and height (0..1 inside)."""
    c = model.camera(cam).id
    pos, rot = data.cam_xpos[c], data.cam_xmat[c].reshape(3, 3)
    v = rot.T @ (np.asarray(point) - pos)  # camera axes: x right, y up, looking along -z
    assert v[2] < 0, f"{cam}: the point is behind the camera"
    f = 0.5 / np.tan(np.radians(model.cam_fovy[c]) / 2)
    aspect = 320 / 240
    return 0.5 + f * v[0] / (-v[2]) / aspect, 0.5 - f * v[1] / (-v[2])


@pytest.mark.parametrize("robots", [None, ("panda", "ur5")])
def test_both_views_frame_the_object_and_every_arm_and_differ(robots):
    scene = Scene(SceneConfig(robots=robots)) if robots else Scene()
    views = _views(scene)
    m, d = scene.model, scene.data
    for cam, img in views.items():
        assert img.std() > 10.0, f"{cam}: a blank image"
        assert img.mean(axis=2).max() - img.mean(axis=2).min() > 100.0, cam
    assert np.abs(views["front"] - views["side"]).mean() > 10.0  # two views, not one
    # the front view holds the object and every arm's base and grasp
    points = [d.xpos[scene.rod_body]] + [d.site_xpos[m.site(f"{a.name}/flange").id] for a in scene.arms]
    points += [np.asarray(b, dtype=float) for b in scene.layout.bases]
    for p in points:
        u, v = _projects(m, d, "front", p)
        assert 0.0 < u < 1.0 and 0.0 < v < 1.0, (p, u, v)
    # the side view is on arm-1's grasp: near the image's centre
    u, v = _projects(m, d, "side", d.site_xpos[m.site(f"{scene.arms[0].name}/flange").id])
    assert abs(u - 0.5) < 0.2 and abs(v - 0.5) < 0.2, (u, v)


def test_the_floor_is_a_grid():
    scene = Scene()
    m = scene.model
    floor = next(g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE)
    mat = m.geom_matid[floor]
    assert mat >= 0 and m.mat_texrepeat[mat].tolist() == [20.0, 20.0]  # 0.1 m squares on the 4 m floor
    img = _views(scene)["front"]
    bottom = img[-60:].mean(axis=2)  # the floor in front of the team: the checker's two shades
    assert np.ptp(np.percentile(bottom, [10, 90])) > 8.0


def test_plain_meshes_get_their_arms_colour_and_a_robots_own_colours_stay():
    from coopload.sim.scene import ARM_COLOURS

    scene = Scene(SceneConfig(robots=("panda", "ur5")))
    m = scene.model
    grey = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)
    seen = {}
    for g in range(m.ngeom):
        body = m.body(m.geom_bodyid[g]).name
        arm = body.split("/")[0]
        if arm in ("arm1", "arm2"):
            assert not np.array_equal(m.geom_rgba[g], grey), body  # no arm geom left in the default grey
            seen.setdefault(arm, set()).add(tuple(np.round(m.geom_rgba[g], 3)))
    assert seen["arm1"] != seen["arm2"]  # the two arms tell apart
    assert tuple(np.round(np.float32(ARM_COLOURS[0]), 3)) in seen["arm1"]
    iiwa = Scene()  # the iiwa14's meshes have colours of their own: kept as its model gives them
    assert np.array_equal(iiwa.model.geom_rgba, iiwa.spec.compile().geom_rgba)
