<!-- Sawyer arm (7 revolute joints) with the project's parallel two-finger gripper.

Kinematics, inertials, joint ranges and position servos follow sawyer_facts.json (from the
RethinkRobotics URDF). Collision geometry is primitive (capsules, boxes) and, for MJX (no
broadphase), no arm geom collides: every contact of a scene is an explicit <pair> declared by
the scene file (fingers-block, block-table, block-block). Gravity compensation on the arm and
gripper bodies stands in for the robot's own controller, so the servos track without sag.
The servos are affine actuators (force = kp (ctrl - q) - kv qdot, clipped to the force
range). Note: while a servo saturates, C MuJoCo's and MJX-Warp's implicitfast drop its kv from
the velocity derivative, MJX's JAX backend keeps it, so the JAX backend departs from C MuJoCo
during saturation (tests/envs/test_backends.py measures both regimes).

Actuators (ctrl order): right_j0..right_j6 position servos (radians), then the two finger
servos (finger_l, finger_r: opening of each finger in metres, 0 closed .. 0.04 open).
-->
<mujoco model="sawyer">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" iterations="5" ls_iterations="8"
          cone="pyramidal" jacobian="dense">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" rgba="0.55 0.1 0.1 1"/>
    <joint axis="0 0 1"/>
    <default class="large">
      <joint damping="0.1" armature="1.0" frictionloss="0.3"/>
      <general biastype="affine" gainprm="800" biasprm="0 -800 -80" forcerange="-80 80"/>
    </default>
    <default class="medium">
      <joint damping="0.1" armature="1.0" frictionloss="0.3"/>
      <general biastype="affine" gainprm="800" biasprm="0 -800 -80" forcerange="-40 40"/>
    </default>
    <default class="small">
      <joint damping="0.1" armature="1.0" frictionloss="0.1"/>
      <general biastype="affine" gainprm="500" biasprm="0 -500 -50" forcerange="-9 9"/>
    </default>
    <default class="finger">
      <joint type="slide" axis="0 1 0" range="0 0.04" damping="2" armature="0.01"/>
      <general biastype="affine" gainprm="400" biasprm="0 -400 -20" forcerange="-20 20" ctrlrange="0 0.04"/>
      <geom type="box" friction="1.5 0.01 0.0001" rgba="0.2 0.2 0.2 1"/>
    </default>
  </default>

  <worldbody>
    <body name="base" pos="0 0 0">
      <inertial mass="2.0687" pos="-0.0006241 -2.8025e-05 0.065404"
                fullinertia="0.0067599 0.0067877 0.0074031 -4.2024e-05 -6.1904e-07 1.5888e-05"/>
      <geom type="capsule" fromto="0 0 0.0 0 0 0.07" size="0.08" rgba="0.2 0.2 0.2 1"/>
      <body name="right_l0" pos="0 0 0.08" gravcomp="1">
        <inertial mass="5.3213" pos="0.0243645 0.0109688 0.143631"
                  quat="0.894821 0.0089945 -0.17028 0.412576" diaginertia="0.0651599 0.0510954 0.0186221"/>
        <joint name="right_j0" class="large" range="-3.0503 3.0503"/>
        <geom type="capsule" fromto="0 0 -0.005 0 0 0.25" size="0.07"/>
        <body name="head" pos="0 0 0.2965" gravcomp="1">
          <inertial mass="1.5795" pos="0.00532226 -2.65473e-05 0.1021"
                    quat="0.999993 7.08384e-05 -0.00359812 -0.000626267" diaginertia="0.0118334 0.00827097 0.00496582"/>
          <geom type="capsule" fromto="-0.005 0 0.02 -0.005 0 0.205" size="0.04"/>
          <geom type="box" pos="0.025 0 0.1" size="0.01 0.13 0.08" rgba="0.1 0.1 0.1 1"/>
        </body>
        <body name="right_l1" pos="0.081 0.05 0.237" quat="1 -1 1 1" gravcomp="1">
          <inertial mass="4.505" pos="-0.0030849 -0.026811 0.092521"
                    quat="0.424888 0.891987 0.132364 -0.0794294" diaginertia="0.0224339 0.0221624 0.00970971"/>
          <joint name="right_j1" class="large" range="-3.8095 2.2736"/>
          <geom type="capsule" fromto="0 0 -0.06 0 0 0.13" size="0.068"/>
          <body name="right_l2" pos="0 -0.14 0.1425" quat="1 1 0 0" gravcomp="1">
            <inertial mass="1.745" pos="-0.00016044 -0.014967 0.13582"
                      quat="0.707831 -0.0524761 0.0516006 0.702537" diaginertia="0.0257928 0.025506 0.00292516"/>
            <joint name="right_j2" class="medium" range="-3.0426 3.0426"/>
            <geom type="capsule" fromto="0 0 -0.15 0 0 0.26" size="0.055"/>
            <body name="right_l3" pos="0 -0.042 0.26" quat="1 -1 0 0" gravcomp="1">
              <inertial mass="2.5097" pos="-0.0048135 -0.0281 -0.084154"
                        quat="0.902999 0.385391 -0.0880901 0.168247" diaginertia="0.0102404 0.0096997 0.00369622"/>
              <joint name="right_j3" class="medium" range="-3.0439 3.0439"/>
              <geom type="capsule" fromto="0 0 -0.115 0 0 0.03" size="0.055"/>
              <body name="right_l4" pos="0 -0.125 -0.1265" quat="1 1 0 0" gravcomp="1">
                <inertial mass="1.1136" pos="-0.00188917 0.00689948 0.134095"
                          quat="0.803247 0.031244 -0.0298409 0.594077" diaginertia="0.0136555 0.0135498 0.00127385"/>
                <joint name="right_j4" class="small" range="-2.9761 2.9761"/>
                <geom type="capsule" fromto="0 0 -0.13 0 0 0.27" size="0.045"/>
                <body name="right_l5" pos="0 0.031 0.275" quat="1 -1 0 0" gravcomp="1">
                  <inertial mass="1.5625" pos="0.0061133 -0.023697 0.076416"
                            quat="0.404076 0.9135 0.0473125 0.00158335" diaginertia="0.00474131 0.00422857 0.00190672"/>
                  <joint name="right_j5" class="small" range="-2.9761 2.9761"/>
                  <geom type="capsule" fromto="0 0 -0.02 0 0 0.1" size="0.045"/>
                  <geom type="capsule" fromto="0 0 0.105 0 -0.082 0.105" size="0.045"/>
                  <body name="right_l6" pos="0 -0.11 0.1053" quat="0.0616248 0.06163 -0.704416 0.704416" gravcomp="1">
                    <inertial mass="0.3292" pos="-8.0726e-06 0.0085838 -0.0049566"
                              quat="0.479044 0.515636 -0.513069 0.491321" diaginertia="0.000360268 0.000311078 0.000214984"/>
                    <joint name="right_j6" class="small" range="-4.7124 4.7124"/>
                    <geom type="capsule" fromto="0 0 -0.02 0 0 0.02" size="0.045"/>
                    <site name="attachment" pos="0 0 0.0245" quat="0 0 0 1"/>
                    <!-- the project's parallel gripper: palm + two sliding fingers -->
                    <body name="gripper" pos="0 0 0.0245" quat="0 0 0 1" gravcomp="1">
                      <inertial mass="0.3" pos="0 0 0.015" diaginertia="0.0003 0.0002 0.0002"/>
                      <geom type="box" pos="0 0 0.015" size="0.02 0.06 0.015" rgba="0.15 0.15 0.15 1"/>
                      <body name="finger_l" pos="0 0 0.03" gravcomp="1">
                        <inertial mass="0.05" pos="0 0.01 0.04" diaginertia="2e-5 2e-5 1e-5"/>
                        <joint name="finger_l" class="finger"/>
                        <geom type="box" pos="0 0.012 0.025" size="0.01 0.006 0.025" rgba="0.3 0.3 0.3 1"/>
                        <geom name="pad_l" class="finger" pos="0 0.005 0.06" size="0.012 0.005 0.018"/>
                      </body>
                      <body name="finger_r" pos="0 0 0.03" gravcomp="1">
                        <inertial mass="0.05" pos="0 -0.01 0.04" diaginertia="2e-5 2e-5 1e-5"/>
                        <joint name="finger_r" class="finger" axis="0 -1 0"/>
                        <geom type="box" pos="0 -0.012 0.025" size="0.01 0.006 0.025" rgba="0.3 0.3 0.3 1"/>
                        <geom name="pad_r" class="finger" pos="0 -0.005 0.06" size="0.012 0.005 0.018"/>
                      </body>
                      <!-- end effector: between the fingertip pads -->
                      <site name="ee" pos="0 0 0.09" size="0.006" rgba="1 1 0 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="base" body2="right_l0"/>
  </contact>

  <actuator>
    <general name="a_j0" joint="right_j0" class="large" ctrlrange="-3.0503 3.0503"/>
    <general name="a_j1" joint="right_j1" class="large" ctrlrange="-3.8095 2.2736"/>
    <general name="a_j2" joint="right_j2" class="medium" ctrlrange="-3.0426 3.0426"/>
    <general name="a_j3" joint="right_j3" class="medium" ctrlrange="-3.0439 3.0439"/>
    <general name="a_j4" joint="right_j4" class="small" ctrlrange="-2.9761 2.9761"/>
    <general name="a_j5" joint="right_j5" class="small" ctrlrange="-2.9761 2.9761"/>
    <general name="a_j6" joint="right_j6" class="small" ctrlrange="-4.7124 4.7124"/>
    <general name="a_finger_l" joint="finger_l" class="finger"/>
    <general name="a_finger_r" joint="finger_r" class="finger"/>
  </actuator>
</mujoco>
