<!--
  Barrett WAM arm (7 DoF, with the wrist), kinematics only (no meshes, no hand), for dqjax.

  Built from the standard Denavit-Hartenberg table of DQ Robotics' BarrettWamArmRobot (dqrobotics
  26.4.0a7, DQ_SerialManipulatorDH: frame i is reached from frame i-1 by
  Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i); joint i turns about z_{i-1}); its link lengths are
  those of Barrett's WAM Arm User's Guide (a_3 = -a_4 = 0.045 m, d_3 = 0.55 m, d_5 = 0.3 m; the
  tool-plate offset d_7 as DQ Robotics has it), with

      joint   d_i [m]   a_i [m]   alpha_i [rad]
        1      0         0         -pi/2
        2      0         0          pi/2
        3      0.55      0.045     -pi/2
        4      0        -0.045      pi/2
        5      0.3       0         -pi/2
        6      0         0          pi/2
        7      0.0609    0          0
      flange   frame 7 itself (DQ Robotics' model has no effector: the tool plate)

  Each body below is DH frame i-1 with the hinge of joint i about its z axis through its origin;
  its child sits at pos = (a_i, 0, d_i), quat = (cos(alpha_i/2), sin(alpha_i/2), 0, 0); the site
  "flange" is frame 7, 0.0609 m along joint 7's axis. The world frame is DQ Robotics' reference
  frame (identity base frame): its origin is the shoulder, where the axes of joints 1 and 2 meet,
  0.346 m above the WAM's mounting plate (the floor and the pedestal below are drawn there; they
  are not part of the chain). qpos = 0 is the DH zero, the arm stretched straight up (flange at
  z = 0.9109 m).

  Joint position limits (the joints' `range`, rad): Barrett's published joint ranges of the 7-DoF
  WAM (WAM Arm User's Guide, "Joint ranges"): J1 +-2.6, J2 +-2.0, J3 +-2.8, J4 [-0.9, 3.1],
  J5 [-4.76, 1.24], J6 +-1.6, J7 +-3.0. Barrett publishes no per-joint velocity, acceleration or
  jerk limits (its safety limits are on the tool's Cartesian speed): the model has no such
  numerics (Chain reads inf; docs/kinematics.md says what the "panda" plant then does). The
  capsules only make the arm visible (contacts are off); their masses are nominal (density
  1000 kg/m^3, inertia from the geoms) and the kinematics do not use them.
-->
<mujoco model="barrett_wam">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 -9.81"/>

  <default>
    <joint type="hinge" axis="0 0 1" damping="0"/>
    <geom type="capsule" contype="0" conaffinity="0" density="1000" rgba="0.85 0.85 0.88 1"/>
    <default class="dark">
      <geom rgba="0.2 0.2 0.22 1"/>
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
    <light name="top" pos="0 0 2.2" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" pos="0 0 -0.346" size="1.5 1.5 0.05" material="grid"/>
    <geom name="pedestal" class="dark" size="0.08" fromto="0 0 -0.346 0 0 -0.1"/>
    <camera name="front" pos="1.6 0 0.45" xyaxes="0 1 0 -0.3 0 1"/>

    <body name="link1">
      <joint name="joint1" range="-2.6 2.6"/>
      <geom name="link1" class="dark" size="0.08" fromto="0 0 -0.1 0 0 0"/>
      <body name="link2" quat="0.7071067811865476 -0.7071067811865476 0 0">
        <joint name="joint2" range="-2.0 2.0"/>
        <geom name="link2" class="dark" size="0.07" fromto="0 0 -0.08 0 0 0.08"/>
        <body name="link3" quat="0.7071067811865476 0.7071067811865476 0 0">
          <joint name="joint3" range="-2.8 2.8"/>
          <geom name="link3" size="0.05" fromto="0 0 0 0 0 0.55"/>
          <geom name="link3_elbow" size="0.04" fromto="0 0 0.55 0.045 0 0.55"/>
          <body name="link4" pos="0.045 0 0.55" quat="0.7071067811865476 -0.7071067811865476 0 0">
            <joint name="joint4" range="-0.9 3.1"/>
            <geom name="link4" class="dark" size="0.045" fromto="0 0 -0.05 0 0 0.05"/>
            <geom name="link4_arm" size="0.04" fromto="0 0 0 -0.045 0 0"/>
            <body name="link5" pos="-0.045 0 0" quat="0.7071067811865476 0.7071067811865476 0 0">
              <joint name="joint5" range="-4.76 1.24"/>
              <geom name="link5" size="0.04" fromto="0 0 0 0 0 0.3"/>
              <body name="link6" pos="0 0 0.3" quat="0.7071067811865476 -0.7071067811865476 0 0">
                <joint name="joint6" range="-1.6 1.6"/>
                <geom name="link6" class="dark" size="0.04" fromto="0 0 -0.04 0 0 0.04"/>
                <body name="link7" quat="0.7071067811865476 0.7071067811865476 0 0">
                  <joint name="joint7" range="-3.0 3.0"/>
                  <geom name="link7" class="dark" size="0.035" fromto="0 0 0 0 0 0.0609"/>
                  <site name="flange" pos="0 0 0.0609" size="0.01" rgba="1 0.3 0.2 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
