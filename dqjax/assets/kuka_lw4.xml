<!--
  KUKA LWR 4 (Light-Weight Robot 4 / LBR 4+) arm, kinematics only (no meshes, no tool), for dqjax.

  Built from the standard Denavit-Hartenberg table of DQ Robotics' KukaLw4Robot (dqrobotics
  26.4.0a7, DQ_SerialManipulatorDH: frame i is reached from frame i-1 by
  Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i); joint i turns about z_{i-1}), with

      joint   d_i [m]   a_i [m]   alpha_i [rad]
        1      0.310     0          pi/2
        2      0         0         -pi/2
        3      0.400     0         -pi/2
        4      0         0          pi/2
        5      0.390     0          pi/2
        6      0         0         -pi/2
        7      0         0          0
      flange   0.078 along z_7 (KUKA's published flange offset; DQ Robotics' model has no
               effector, so its frame 7 is the wrist centre: tests set its effector to this)

  Each body below is DH frame i-1 with the hinge of joint i about its z axis through its origin;
  its child sits at pos = (a_i, 0, d_i), quat = (cos(alpha_i/2), sin(alpha_i/2), 0, 0). The
  world frame is DQ Robotics' reference frame (identity base frame). qpos = 0 is the DH zero,
  the arm stretched straight up (flange at z = 1.178 m).

  Joint position limits (the joints' `range`, rad) and speed limits (custom numeric
  "velocity_limit", rad/s): KUKA's published axis data of the LWR 4+ ("Lightweight Robot 4+
  Specification"), A1-A7: +-170, +-120, +-170, +-120, +-170, +-120, +-170 deg and 110, 110, 128,
  128, 204, 184, 184 deg/s. KUKA publishes no joint acceleration or jerk limits: the model has no
  "acceleration_limit" / "jerk_limit" numerics (Chain reads inf; docs/kinematics.md says what the
  "panda" plant then does). The capsules only make the arm visible (contacts are off); their
  masses are nominal (density 1000 kg/m^3, inertia from the geoms) and the kinematics do not use
  them.
-->
<mujoco model="kuka_lw4">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 -9.81"/>

  <custom>
    <numeric name="velocity_limit"
             data="1.9198621771937625 1.9198621771937625 2.234021442552742 2.234021442552742
                   3.5604716740684323 3.2114058236695664 3.2114058236695664"/>
  </custom>

  <default>
    <joint type="hinge" axis="0 0 1" damping="0"/>
    <geom type="capsule" contype="0" conaffinity="0" density="1000" rgba="0.95 0.55 0.1 1"/>
    <default class="dark">
      <geom rgba="0.25 0.25 0.28 1"/>
    </default>
  </default>

  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.85 0.85 0.85" rgb2="0.7 0.7 0.7"
             width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.05"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 2.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1.5 1.5 0.05" material="grid"/>
    <geom name="base" class="dark" size="0.07" fromto="0 0 0 0 0 0.1"/>
    <camera name="front" pos="1.8 0 0.8" xyaxes="0 1 0 -0.3 0 1"/>

    <body name="link1">
      <joint name="joint1" range="-2.9670597283903604 2.9670597283903604"/>
      <geom name="link1" size="0.06" fromto="0 0 0.1 0 0 0.31"/>
      <body name="link2" pos="0 0 0.31" quat="0.7071067811865476 0.7071067811865476 0 0">
        <joint name="joint2" range="-2.0943951023931953 2.0943951023931953"/>
        <geom name="link2" class="dark" size="0.06" fromto="0 0 -0.06 0 0 0.06"/>
        <body name="link3" quat="0.7071067811865476 -0.7071067811865476 0 0">
          <joint name="joint3" range="-2.9670597283903604 2.9670597283903604"/>
          <geom name="link3" size="0.06" fromto="0 0 0 0 0 0.4"/>
          <body name="link4" pos="0 0 0.4" quat="0.7071067811865476 -0.7071067811865476 0 0">
            <joint name="joint4" range="-2.0943951023931953 2.0943951023931953"/>
            <geom name="link4" class="dark" size="0.06" fromto="0 0 -0.06 0 0 0.06"/>
            <body name="link5" quat="0.7071067811865476 0.7071067811865476 0 0">
              <joint name="joint5" range="-2.9670597283903604 2.9670597283903604"/>
              <geom name="link5" size="0.055" fromto="0 0 0 0 0 0.39"/>
              <body name="link6" pos="0 0 0.39" quat="0.7071067811865476 0.7071067811865476 0 0">
                <joint name="joint6" range="-2.0943951023931953 2.0943951023931953"/>
                <geom name="link6" class="dark" size="0.05" fromto="0 0 -0.05 0 0 0.05"/>
                <body name="link7" quat="0.7071067811865476 -0.7071067811865476 0 0">
                  <joint name="joint7" range="-2.9670597283903604 2.9670597283903604"/>
                  <geom name="link7" class="dark" size="0.045" fromto="0 0 0 0 0 0.078"/>
                  <site name="flange" pos="0 0 0.078" size="0.01" rgba="1 0.3 0.2 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
