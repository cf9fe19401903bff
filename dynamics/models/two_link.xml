<!-- The lecture's planar two-link arm (lagrax.dynamics.planar_two_link with its defaults).

     Point masses m1 = m2 = 1 kg at the ends of massless links l1 = l2 = 1 m; both joints turn
     about z; q1 is measured from the x axis, q2 relative to link 1; gravity 9.81 m/s^2 along -y,
     so P = m g y. MuJoCo refuses a moving body without rotational inertia, so each point mass
     carries 1e-12 kg m^2 about every axis: M(MuJoCo) = M(closed form) + 1e-12 [[2, 1], [1, 1]].
-->
<mujoco model="two_link">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.001" gravity="0 -9.81 0">
    <flag contact="disable" constraint="disable" eulerdamp="disable"/>
  </option>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0" armature="0" frictionloss="0" stiffness="0"/>
    <geom contype="0" conaffinity="0" group="1" rgba="0.3 0.5 0.8 1"/>
  </default>
  <worldbody>
    <body name="link1">
      <joint name="joint1"/>
      <inertial pos="1 0 0" mass="1" diaginertia="1e-12 1e-12 1e-12"/>
      <geom type="capsule" fromto="0 0 0 1 0 0" size="0.02"/>
      <geom type="sphere" pos="1 0 0" size="0.06"/>
      <body name="link2" pos="1 0 0">
        <joint name="joint2"/>
        <inertial pos="1 0 0" mass="1" diaginertia="1e-12 1e-12 1e-12"/>
        <geom type="capsule" fromto="0 0 0 1 0 0" size="0.02"/>
        <geom type="sphere" pos="1 0 0" size="0.06"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor1" joint="joint1" gear="1"/>
    <motor name="motor2" joint="joint2" gear="1"/>
  </actuator>
</mujoco>
