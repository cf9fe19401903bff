<!-- A planar 3-link arm: three uniform solid rods (radius 2 cm) in the x-y plane.

     Link lengths 0.5, 0.4, 0.3 m and masses 2.0, 1.5, 1.0 kg; every joint turns about z at the
     end of the previous link; q measured from the x axis (q1) and relative to the previous link;
     gravity 9.81 m/s^2 along -y. Each rod's inertia about its centre: m r^2 / 2 about its own
     axis (x), m (3 r^2 + l^2) / 12 about y and z.
-->
<mujoco model="planar_3link">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.001" gravity="0 -9.81 0">
    <flag contact="disable" constraint="disable" eulerdamp="disable"/>
  </option>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0" armature="0" frictionloss="0" stiffness="0"/>
    <geom type="capsule" size="0.02" contype="0" conaffinity="0" group="1" rgba="0.8 0.5 0.3 1"/>
  </default>
  <worldbody>
    <body name="link1">
      <joint name="joint1"/>
      <inertial pos="0.25 0 0" mass="2.0" diaginertia="0.0004 0.04186666666666667 0.04186666666666667"/>
      <geom fromto="0 0 0 0.5 0 0"/>
      <body name="link2" pos="0.5 0 0">
        <joint name="joint2"/>
        <inertial pos="0.2 0 0" mass="1.5" diaginertia="0.0003 0.02015 0.02015"/>
        <geom fromto="0 0 0 0.4 0 0"/>
        <body name="link3" pos="0.4 0 0">
          <joint name="joint3"/>
          <inertial pos="0.15 0 0" mass="1.0" diaginertia="0.0002 0.0076 0.0076"/>
          <geom fromto="0 0 0 0.3 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor1" joint="joint1" gear="1"/>
    <motor name="motor2" joint="joint2" gear="1"/>
    <motor name="motor3" joint="joint3" gear="1"/>
  </actuator>
</mujoco>
