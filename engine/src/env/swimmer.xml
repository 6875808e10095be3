<!-- prr's swimmer for SwimmerGather, written from the facts of rllab's model (the paper's section
     4.2): three capsules in a chain on a free planar base (slide x, slide y, hinge z), two limited
     hinges driven by motors, swimming through a viscous medium. MuJoCo 3 has no collision="predefined":
     contype/conaffinity 0 on every geom gives the same "no contacts at all". The balls, walls and
     floor of the gather arena are not bodies (they never touch the swimmer): the environment keeps
     the balls itself. -->
<mujoco model="prr-swimmer-gather">
  <compiler inertiafromgeom="true" angle="degree"/>
  <option timestep="0.001" integrator="Euler" iterations="1000" density="4000" viscosity="0.1">
    <flag warmstart="disable"/>
  </option>
  <default>
    <geom type="capsule" size="0.1" density="1000" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="torso" pos="0 0 0">
      <joint name="slider1" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="slider2" type="slide" pos="0 0 0" axis="0 1 0"/>
      <joint name="rot" type="hinge" pos="0 0 0" axis="0 0 1"/>
      <geom name="torso" fromto="1.5 0 0 0.5 0 0"/>
      <body name="mid" pos="0.5 0 0">
        <joint name="rot2" type="hinge" pos="0 0 0" axis="0 0 1" limited="true" range="-100 100"/>
        <geom name="mid" fromto="0 0 0 -1 0 0"/>
        <body name="back" pos="-1 0 0">
          <joint name="rot3" type="hinge" pos="0 0 0" axis="0 0 1" limited="true" range="-100 100"/>
          <geom name="back" fromto="0 0 0 -1 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="rot2" joint="rot2" ctrllimited="true" ctrlrange="-50 50"/>
    <motor name="rot3" joint="rot3" ctrllimited="true" ctrlrange="-50 50"/>
  </actuator>
</mujoco>
