<!--
  Franka Emika Panda built from primitive geoms (no meshes) for the CSP simulation.

  Kinematics (link offsets, joint axes, joint ranges) follow Franka's published URDF/DH parameters.
  The shapes are coarse capsules/boxes: good enough for contacts with the workspace and for cameras,
  cheap to collide.  The fingers are modelled more carefully than the rest because every task touches
  the world with them: flat, high-friction pads whose centre ("eef" site) is 0.1034 m from the hand
  origin, as on the real gripper.

  Contact filtering: robot geoms use contype=2 / conaffinity=1, scene geoms keep the default 1/1, so the
  robot collides with the scene but never with itself (no self-collision pairs to tune).
  Gravity compensation (body gravcomp) is switched on by csp_sim.robot before compiling.
-->
<mujoco model="csp_panda">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="arm">
      <joint type="hinge" axis="0 0 1" armature="0.1" damping="1.0" frictionloss="0.0"/>
      <geom type="capsule" contype="2" conaffinity="1" condim="3" friction="0.8 0.005 0.0001"
            material="panda_white" group="0" density="0"/>
      <position ctrllimited="true" forcelimited="true"/>
      <default class="arm_dark">
        <geom material="panda_dark"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" armature="0.01" damping="2.0"/>
        <geom type="box" material="panda_dark" condim="4" friction="1.2 0.02 0.0005"
              solref="0.004 1" solimp="0.95 0.99 0.001"/>
        <default class="pad">
          <geom material="pad_rubber" priority="1" condim="6" friction="1.6 0.03 0.001"/>
        </default>
      </default>
    </default>
  </default>

  <asset>
    <material name="panda_white" rgba="0.92 0.93 0.93 1" specular="0.2" shininess="0.2" reflectance="0"/>
    <material name="panda_dark" rgba="0.22 0.22 0.24 1" specular="0.2" shininess="0.2" reflectance="0"/>
    <material name="pad_rubber" rgba="0.08 0.08 0.08 1" specular="0" shininess="0" reflectance="0"/>
  </asset>

  <worldbody>
    <body name="link0" childclass="arm">
      <inertial pos="-0.04 0 0.05" mass="0.63" diaginertia="0.0032 0.0039 0.0043"/>
      <geom name="link0_base" type="cylinder" pos="0 0 0.06" size="0.09 0.06" class="arm_dark"/>
      <geom name="link0_column" fromto="-0.03 0 0.1 0 0 0.22" size="0.07"/>

      <body name="link1" pos="0 0 0.333">
        <inertial pos="0.0039 0.0021 -0.0476" mass="4.97" diaginertia="0.042 0.042 0.0092"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom name="link1_column" fromto="0 0 -0.19 0 0 -0.06" size="0.065"/>
        <geom name="link1_shoulder" type="cylinder" quat="0.7071068 0.7071068 0 0" size="0.065 0.06"/>

        <body name="link2" quat="0.7071068 -0.7071068 0 0">
          <inertial pos="-0.0031 -0.0287 0.0035" mass="0.65" diaginertia="0.0080 0.0281 0.0260"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom name="link2_upper" fromto="0 0 0 0 -0.22 0" size="0.06"/>

          <body name="link3" pos="0 -0.316 0" quat="0.7071068 0.7071068 0 0">
            <inertial pos="0.0275 0.0393 -0.0665" mass="3.23" diaginertia="0.0372 0.0362 0.0108"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom name="link3_upper" fromto="0 0 -0.12 0 0 -0.02" size="0.06"/>
            <geom name="link3_elbow" fromto="0 0 0 0.0825 0 0" size="0.055"/>

            <body name="link4" pos="0.0825 0 0" quat="0.7071068 0.7071068 0 0">
              <inertial pos="-0.0532 0.1044 0.0275" mass="3.59" diaginertia="0.0259 0.0196 0.0283"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom name="link4_elbow" type="cylinder" size="0.055 0.06" class="arm_dark"/>
              <geom name="link4_fore" fromto="0 0 0 -0.0825 0.11 0" size="0.055"/>

              <body name="link5" pos="-0.0825 0.384 0" quat="0.7071068 -0.7071068 0 0">
                <inertial pos="-0.0120 0.0411 -0.0384" mass="1.23" diaginertia="0.0355 0.0295 0.0086"/>
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom name="link5_fore" fromto="0 0 -0.26 0 0 -0.05" size="0.05"/>
                <geom name="link5_wrist" fromto="0 0.07 -0.17 0 0.07 -0.02" size="0.035"/>

                <body name="link6" quat="0.7071068 0.7071068 0 0">
                  <inertial pos="0.0601 -0.0141 -0.0105" mass="1.67" diaginertia="0.0020 0.0044 0.0054"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom name="link6_joint" type="cylinder" pos="0 0 -0.01" size="0.055 0.05" class="arm_dark"/>
                  <geom name="link6_arm" fromto="0 0 0 0.088 0 0" size="0.045"/>

                  <body name="link7" pos="0.088 0 0" quat="0.7071068 0.7071068 0 0">
                    <inertial pos="0.0105 -0.0043 0.0616" mass="0.74" diaginertia="0.0125 0.0100 0.0048"/>
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom name="link7_flange" type="cylinder" pos="0 0 0.06" size="0.045 0.045" class="arm_dark"/>

                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial pos="-0.01 0 0.03" mass="0.73" diaginertia="0.0010 0.0025 0.0017"/>
                      <geom name="hand_body" type="box" pos="0 0 0.032" size="0.028 0.095 0.024"/>
                      <geom name="hand_mount" type="cylinder" pos="0 0 0.004" size="0.04 0.004" class="arm_dark"/>
                      <site name="eef" pos="0 0 0.1034" size="0.004" rgba="1 0.2 0.2 0.6" group="4"/>

                      <body name="left_finger" pos="0 0 0.0584">
                        <inertial pos="0 0.006 0.025" mass="0.015" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_joint1" class="finger"/>
                        <geom name="left_finger_upper" class="finger" pos="0 0.0065 0.019" size="0.009 0.0045 0.019"/>
                        <geom name="left_finger_pad" class="pad" pos="0 0.0045 0.045" size="0.008 0.0035 0.009"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1">
                        <inertial pos="0 0.006 0.025" mass="0.015" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_joint2" class="finger"/>
                        <geom name="right_finger_upper" class="finger" pos="0 0.0065 0.019" size="0.009 0.0045 0.019"/>
                        <geom name="right_finger_pad" class="pad" pos="0 0.0045 0.045" size="0.008 0.0035 0.009"/>
                      </body>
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

  <tendon>
    <!-- Mean finger opening: the gripper actuator drives this, the equality keeps both fingers equal. -->
    <fixed name="finger_mean">
      <joint joint="finger_joint1" coef="0.5"/>
      <joint joint="finger_joint2" coef="0.5"/>
    </fixed>
  </tendon>

  <equality>
    <joint name="finger_coupling" joint1="finger_joint1" joint2="finger_joint2"
           solref="0.005 1" solimp="0.95 0.99 0.001"/>
  </equality>

  <actuator>
    <!-- Stiff joint position servos (kp in N m/rad, kv in N m s/rad); torque limits as on the real arm. -->
    <position name="actuator1" class="arm" joint="joint1" kp="4000" kv="200" ctrlrange="-2.8973 2.8973" forcerange="-87 87"/>
    <position name="actuator2" class="arm" joint="joint2" kp="4000" kv="200" ctrlrange="-1.7628 1.7628" forcerange="-87 87"/>
    <position name="actuator3" class="arm" joint="joint3" kp="3500" kv="150" ctrlrange="-2.8973 2.8973" forcerange="-87 87"/>
    <position name="actuator4" class="arm" joint="joint4" kp="3500" kv="150" ctrlrange="-3.0718 -0.0698" forcerange="-87 87"/>
    <position name="actuator5" class="arm" joint="joint5" kp="2000" kv="50" ctrlrange="-2.8973 2.8973" forcerange="-12 12"/>
    <position name="actuator6" class="arm" joint="joint6" kp="2000" kv="50" ctrlrange="-0.0175 3.7525" forcerange="-12 12"/>
    <position name="actuator7" class="arm" joint="joint7" kp="2000" kv="50" ctrlrange="-2.8973 2.8973" forcerange="-12 12"/>
    <!-- Gripper: ctrl is the target opening of EACH finger in metres (0 closed .. 0.04 open). -->
    <position name="gripper" class="arm" tendon="finger_mean" kp="8000" kv="100" ctrlrange="0 0.04" forcerange="-80 80"/>
  </actuator>

</mujoco>
