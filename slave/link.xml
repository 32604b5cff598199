<!-- telemu's single-link arm for MuJoCo (slave.plant.kind = "mujoco", docs/contact.md).
     The numbers here are placeholders: telemu writes the config's J, B, K_t and wall into the
     loaded model (slave/mujoco_arm.py), so this file and the RK4 arm are the same arm.
     The wall is the hinge's limit, a soft constraint: solreflimit and solimplimit are set from
     slave.wall's stiffness and damping. The link's geom collides with nothing; it is for viewers. -->
<mujoco model="telemu-link">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.00025" integrator="RK4" gravity="0 0 0"/>
  <worldbody>
    <body name="link">
      <joint name="hinge" type="hinge" axis="0 0 1" damping="0.207"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.012 0.012 0.012"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor" joint="hinge" gear="2"/>
  </actuator>
</mujoco>
