<!--
  Franka Emika Panda arm, kinematics only (no meshes, no hand), for dqjax.

  Built from Franka's published modified Denavit-Hartenberg parameters (Craig's convention):
  frame i is reached from frame i-1 by Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i), with

      joint   a_{i-1} [m]   d_i [m]   alpha_{i-1} [rad]
        1       0            0.333       0
        2       0            0           -pi/2
        3       0            0.316        pi/2
        4       0.0825       0            pi/2
        5      -0.0825       0.384       -pi/2
        6       0            0            pi/2
        7       0.088        0            pi/2
      flange    0            0.107        0

  Each body below is the DH frame of its joint: pos = (a, -d sin(alpha), d cos(alpha)),
  quat = (cos(alpha/2), sin(alpha/2), 0, 0), and its hinge turns about the body's z axis through
  the body origin. The site "flange" is 0.107 m along joint 7's z axis. qpos = 0 is the DH zero
  configuration (no joint has a `ref`).

  Joint position limits are the joints' `range` (rad); joint velocity (rad/s), acceleration
  (rad/s^2) and jerk (rad/s^3) limits are the custom numerics "velocity_limit",
  "acceleration_limit" and "jerk_limit" (one value per joint, in joint order). All of them are
  Franka Emika's published control limits ("Robot and interface specifications", FCI
  documentation; the limits libfranka's franka::limitRate enforces; shared/design/panda_dynamics.md).

  Dynamics (used only by the "mjx" plant, dqjax.mjx_plant; they change no frame, so the
  kinematics are those of the kinematics-only model, a test checks it): each link's <inertial>
  (mass, centre of mass, full inertia at the centre of mass in the body frame, Ixx Iyy Izz Ixy
  Ixz Iyz) is MuJoCo Menagerie's franka_emika_panda (Apache-2.0; shared/design/panda_dynamics.md),
  whose body frames are these DH frames; link0 (the base) is fixed to the world and has none
  here. Every joint has Menagerie's armature 0.1 kg m^2 and damping 1 N m s/rad. The motors
  (one per joint, torque = ctrl) carry Franka's published torque limits as their ctrlrange,
  87 N m (joints 1-4) and 12 N m (5-7): the one source of those limits. The capsules only make
  the arm visible (contacts are off); with explicit <inertial> elements their masses are unused.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 -9.81"/>

  <custom>
    <numeric name="velocity_limit" data="2.175 2.175 2.175 2.175 2.61 2.61 2.61"/>
    <numeric name="acceleration_limit" data="15 7.5 10 12.5 15 20 20"/>
    <numeric name="jerk_limit" data="7500 3750 5000 6250 7500 10000 10000"/>
  </custom>

  <default>
    <joint type="hinge" axis="0 0 1" armature="0.1" damping="1"/>
    <geom type="capsule" contype="0" conaffinity="0" density="1000" rgba="0.92 0.92 0.95 1"/>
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
    <geom name="base" class="dark" size="0.06" fromto="0 0 0 0 0 0.1"/>
    <camera name="front" pos="1.6 0 0.7" xyaxes="0 1 0 -0.3 0 1"/>

    <body name="link1" pos="0 0 0.333">
      <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762" fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
      <joint name="joint1" range="-2.8973 2.8973"/>
      <geom name="link1" size="0.06" fromto="0 0 -0.2 0 0 0"/>
      <body name="link2" quat="0.7071067811865476 -0.7071067811865476 0 0">
        <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495" fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
        <joint name="joint2" range="-1.7628 1.7628"/>
        <geom name="link2" class="dark" size="0.06" fromto="0 0 -0.06 0 0 0.06"/>
        <geom name="link2_arm" size="0.06" fromto="0 0 0 0 -0.316 0"/>
        <body name="link3" pos="0 -0.316 0" quat="0.7071067811865476 0.7071067811865476 0 0">
          <inertial mass="3.228604" pos="0.027518 0.039252 -0.066502" fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
          <joint name="joint3" range="-2.8973 2.8973"/>
          <geom name="link3" size="0.055" fromto="0 0 0 0.0825 0 0"/>
          <body name="link4" pos="0.0825 0 0" quat="0.7071067811865476 0.7071067811865476 0 0">
            <inertial mass="3.587895" pos="-0.05317 0.104419 0.027454" fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
            <joint name="joint4" range="-3.0718 -0.0698"/>
            <geom name="link4" class="dark" size="0.055" fromto="0 0 -0.05 0 0 0.05"/>
            <geom name="link4_arm" size="0.055" fromto="0 0 0 -0.0825 0.384 0"/>
            <body name="link5" pos="-0.0825 0.384 0"
                  quat="0.7071067811865476 -0.7071067811865476 0 0">
              <inertial mass="1.225946" pos="-0.011953 0.041065 -0.038437" fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
              <joint name="joint5" range="-2.8973 2.8973"/>
              <geom name="link5" size="0.05" fromto="0 0 -0.05 0 0 0"/>
              <body name="link6" quat="0.7071067811865476 0.7071067811865476 0 0">
                <inertial mass="1.666555" pos="0.060149 -0.014117 -0.010517" fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                <joint name="joint6" range="-0.0175 3.7525"/>
                <geom name="link6" class="dark" size="0.05" fromto="0 0 -0.04 0 0 0.04"/>
                <geom name="link6_arm" size="0.045" fromto="0 0 0 0.088 0 0"/>
                <body name="link7" pos="0.088 0 0" quat="0.7071067811865476 0.7071067811865476 0 0">
                  <inertial mass="0.735522" pos="0.010517 -0.004252 0.061597" fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                  <joint name="joint7" range="-2.8973 2.8973"/>
                  <geom name="link7" class="dark" size="0.045" fromto="0 0 -0.03 0 0 0.107"/>
                  <site name="flange" pos="0 0 0.107" size="0.01" rgba="1 0.3 0.2 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="joint1" joint="joint1" ctrlrange="-87 87"/>
    <motor name="joint2" joint="joint2" ctrlrange="-87 87"/>
    <motor name="joint3" joint="joint3" ctrlrange="-87 87"/>
    <motor name="joint4" joint="joint4" ctrlrange="-87 87"/>
    <motor name="joint5" joint="joint5" ctrlrange="-12 12"/>
    <motor name="joint6" joint="joint6" ctrlrange="-12 12"/>
    <motor name="joint7" joint="joint7" ctrlrange="-12 12"/>
  </actuator>
</mujoco>
