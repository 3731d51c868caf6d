<!--
  Foam Stop: a textureless compliant foam block (same colour as the table, no texture) whose top
  rides on a vertical spring-damper slide. Its planar pose and its height (one of three; hidden
  from the policy) are set per episode through the body `foam_base` (per-episode model body_pos; MJX does not
  move children of mocap bodies), whose origin is the
  undeformed top surface; the block reaches 8 cm down, so lower blocks sink into the
  (non-colliding) table. Only the finger pads can touch it (foam contype 4, pads conaffinity 4).
  Stiffness / damping are set by sim/tasks/foam_stop.py from its config.
-->
<mujoco model="foam_stop">
  <include file="vx300s.xml"/>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="0" offsamples="0"/></visual>
  <worldbody>
    <light pos="0.3 -0.5 1.5" dir="0 0.3 -1" directional="true" castshadow="false"/>
    <geom name="table" type="plane" size="1 1 0.05" rgba="0.55 0.45 0.35 1" contype="1" conaffinity="0"/>
    <camera name="front" pos="1.0 0 0.6" xyaxes="0 1 0 -0.5 0 0.85"/>
    <camera name="top" pos="0.35 0 1.0" xyaxes="0 -1 0 1 0 0"/>
    <body name="foam_base" pos="0.35 0 0.06">
      <body name="foam_top" gravcomp="1">
        <joint name="foam_z" type="slide" axis="0 0 1" range="-0.04 0.002" stiffness="1500" damping="15"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
        <geom name="foam" type="box" pos="0 0 -0.04" size="0.05 0.05 0.04" rgba="0.55 0.45 0.35 1"
              contype="4" conaffinity="0" condim="3" friction="1 0.005 0.0001"/>
      </body>
    </body>
  </worldbody>
</mujoco>
