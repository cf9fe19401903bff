<!-- A 6-joint spatial arm with UR5-like proportions, written for lagrax.

     Kinematics of the UR5 layout (z up, arm stretched along +x at q = 0): shoulder pan about z
     0.089159 m above the base; shoulder lift, elbow and wrist 1 about parallel horizontal axes,
     with a 0.425 m upper arm and a 0.39225 m forearm; wrist 2 about the wrist's vertical axis;
     wrist 3 about the flange axis. Link masses (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879 kg) are
     those UR publishes for the UR5; the inertias are of solid cylinders (r = 6 cm, 3.75 cm for
     the last link) of the link lengths, about their centres: m (3 r^2 + h^2) / 12 across,
     m r^2 / 2 along. A 0.3 kg tool adapter (a body without a joint) is welded to the last link
     and a 4 kg base is fixed to the world; gravity 9.81 m/s^2 along -z.
-->
<mujoco model="arm6">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.001" gravity="0 0 -9.81">
    <flag contact="disable" constraint="disable" eulerdamp="disable"/>
  </option>
  <default>
    <joint type="hinge" damping="0" armature="0" frictionloss="0" stiffness="0"/>
    <geom type="capsule" size="0.05" contype="0" conaffinity="0" group="1" rgba="0.6 0.65 0.7 1"/>
  </default>
  <worldbody>
    <body name="base">
      <inertial pos="0 0 0.04" mass="4.0" diaginertia="0.00573333 0.00573333 0.0072"/>
      <geom type="cylinder" size="0.06 0.04" pos="0 0 0.04"/>
      <body name="shoulder_link" pos="0 0 0.089159">
        <joint name="shoulder_pan" axis="0 0 1"/>
        <inertial pos="0 0 0" mass="3.7" diaginertia="0.0102675 0.0102675 0.00666"/>
        <geom fromto="0 0 -0.05 0 0 0.05" size="0.06"/>
        <body name="upper_arm_link" pos="0 0.13585 0" quat="0.7071067811865476 0 0.7071067811865476 0">
          <joint name="shoulder_lift" axis="0 1 0"/>
          <inertial pos="0 0 0.2125" mass="8.393" diaginertia="0.133886 0.133886 0.0151074"/>
          <geom fromto="0 0 0 0 0 0.425"/>
          <body name="forearm_link" pos="0 -0.1197 0.425">
            <joint name="elbow" axis="0 1 0"/>
            <inertial pos="0 0 0.196125" mass="2.275" diaginertia="0.0312168 0.0312168 0.004095"/>
            <geom fromto="0 0 0 0 0 0.39225" size="0.04"/>
            <body name="wrist_1_link" pos="0 0 0.39225" quat="0.7071067811865476 0 0.7071067811865476 0">
              <joint name="wrist_1" axis="0 1 0"/>
              <inertial pos="0 0.03 0" mass="1.219" diaginertia="0.0025599 0.0021942 0.0025599"/>
              <geom fromto="0 -0.03 0 0 0.093 0" size="0.04"/>
              <body name="wrist_2_link" pos="0 0.093 0">
                <joint name="wrist_2" axis="0 0 1"/>
                <inertial pos="0 0 0.05" mass="1.219" diaginertia="0.0025599 0.0025599 0.0021942"/>
                <geom fromto="0 0 0 0 0 0.09465" size="0.04"/>
                <body name="wrist_3_link" pos="0 0 0.09465">
                  <joint name="wrist_3" axis="0 1 0"/>
                  <inertial pos="0 0.065 0" mass="0.1879" diaginertia="8.46959e-05 0.000132117 8.46959e-05"/>
                  <geom fromto="0 0.05 0 0 0.0823 0" size="0.0375"/>
                  <body name="tool" pos="0 0.0823 0">
                    <inertial pos="0 0.025 0" mass="0.3" diaginertia="0.0001825 0.00024 0.0001825"/>
                    <geom type="cylinder" size="0.04 0.025" pos="0 0.025 0" quat="0.7071067811865476 0.7071067811865476 0 0"/>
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
    <motor name="shoulder_pan" joint="shoulder_pan" gear="1"/>
    <motor name="shoulder_lift" joint="shoulder_lift" gear="1"/>
    <motor name="elbow" joint="elbow" gear="1"/>
    <motor name="wrist_1" joint="wrist_1" gear="1"/>
    <motor name="wrist_2" joint="wrist_2" gear="1"/>
    <motor name="wrist_3" joint="wrist_3" gear="1"/>
  </actuator>
</mujoco>
