<!--
  KUKA LBR iiwa 14 R820, written for coopload from shared/reference/iiwa14-parameters.md.
  One file serves MuJoCo (mujoco.MjModel.from_xml_path) and Pinocchio
  (pinocchio.buildModelFromMJCF). Units: m, kg, kg*m^2, rad, N*m.
  Joint damping and armature are zero so that both engines integrate the same
  rigid-body dynamics. Geoms are visual primitives only (no contacts): the arms
  touch the world through the grasp welds, not through collisions.
  The "flange" site is the end-effector frame of the bare arm.
-->
<mujoco model="iiwa14">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="base" pos="0 0 0" quat="1 0 0 0">
      <inertial pos="-0.1 0 0.07" mass="5.0" diaginertia="0.05 0.06 0.03"/>
      <geom name="base_geom" type="cylinder" size="0.1 0.08" pos="0 0 0.08" rgba="0.35 0.35 0.38 1" contype="0" conaffinity="0"/>
      <body name="link1" pos="0 0 0.1575" quat="1 0 0 0">
        <inertial pos="0 -0.03 0.12" mass="5.76" diaginertia="0.0333 0.033 0.0123"/>
        <joint name="joint1" type="hinge" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-320 320"/>
        <geom name="link1_geom" type="capsule" size="0.07" fromto="0 0 0 0 0 0.2025" rgba="1 0.45 0 1" contype="0" conaffinity="0"/>
        <body name="link2" pos="0 0 0.2025" quat="0 0 1 1">
          <inertial pos="0.0003 0.059 0.042" mass="6.35" quat="0 0 1 1" diaginertia="0.0305 0.0304 0.011"/>
          <joint name="joint2" type="hinge" axis="0 0 1" range="-2.0944 2.0944" actuatorfrcrange="-320 320"/>
          <geom name="link2_geom" type="capsule" size="0.07" fromto="0 0 0 0 0.2045 0" rgba="0.9 0.9 0.9 1" contype="0" conaffinity="0"/>
          <body name="link3" pos="0 0.2045 0" quat="0 0 1 1">
            <inertial pos="0 0.03 0.13" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
            <joint name="joint3" type="hinge" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-176 176"/>
            <geom name="link3_geom" type="capsule" size="0.065" fromto="0 0 0 0 0 0.2155" rgba="1 0.45 0 1" contype="0" conaffinity="0"/>
            <body name="link4" pos="0 0 0.2155" quat="1 1 0 0">
              <inertial pos="0 0.067 0.034" mass="3.5" quat="1 1 0 0" diaginertia="0.017 0.0164 0.006"/>
              <joint name="joint4" type="hinge" axis="0 0 1" range="-2.0944 2.0944" actuatorfrcrange="-176 176"/>
              <geom name="link4_geom" type="capsule" size="0.065" fromto="0 0 0 0 0.1845 0" rgba="0.9 0.9 0.9 1" contype="0" conaffinity="0"/>
              <body name="link5" pos="0 0.1845 0" quat="0 0 1 1">
                <inertial pos="0.0001 0.021 0.076" mass="3.5" diaginertia="0.01 0.0087 0.00449"/>
                <joint name="joint5" type="hinge" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-110 110"/>
                <geom name="link5_geom" type="capsule" size="0.06" fromto="0 0 0 0 0 0.2155" rgba="1 0.45 0 1" contype="0" conaffinity="0"/>
                <body name="link6" pos="0 0 0.2155" quat="1 1 0 0">
                  <inertial pos="0 0.0006 0.0004" mass="1.8" quat="1 1 0 0" diaginertia="0.0049 0.0047 0.0036"/>
                  <joint name="joint6" type="hinge" axis="0 0 1" range="-2.0944 2.0944" actuatorfrcrange="-40 40"/>
                  <geom name="link6_geom" type="capsule" size="0.055" fromto="0 0 0 0 0.081 0" rgba="0.9 0.9 0.9 1" contype="0" conaffinity="0"/>
                  <body name="link7" pos="0 0.081 0" quat="0 0 1 1">
                    <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                    <joint name="joint7" type="hinge" axis="0 0 1" range="-3.05433 3.05433" actuatorfrcrange="-40 40"/>
                    <geom name="link7_geom" type="cylinder" size="0.04 0.0225" pos="0 0 0.0225" rgba="0.3 0.3 0.3 1" contype="0" conaffinity="0"/>
                    <site name="flange" pos="0 0 0.045" quat="1 0 0 0" size="0.01"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor1" joint="joint1" ctrlrange="-320 320"/>
    <motor name="motor2" joint="joint2" ctrlrange="-320 320"/>
    <motor name="motor3" joint="joint3" ctrlrange="-176 176"/>
    <motor name="motor4" joint="joint4" ctrlrange="-176 176"/>
    <motor name="motor5" joint="joint5" ctrlrange="-110 110"/>
    <motor name="motor6" joint="joint6" ctrlrange="-40 40"/>
    <motor name="motor7" joint="joint7" ctrlrange="-40 40"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 0.5 0 -1.2 0 0.9 0"/>
  </keyframe>
</mujoco>
