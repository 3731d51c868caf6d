<!-- bare scene: the follower arm on a table, no task object (used by robot tests and the wrench proxy) -->
<mujoco model="vx300s_table">
  <include file="vx300s.xml"/>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="0" offsamples="0"/></visual>
  <worldbody>
    <light pos="0.3 -0.5 1.5" dir="0 0.3 -1" directional="true" castshadow="false"/>
    <geom name="table" type="plane" size="1 1 0.05" rgba="0.55 0.45 0.35 1" contype="1" conaffinity="0"/>
    <camera name="front" pos="1.0 0 0.6" xyaxes="0 1 0 -0.5 0 0.85"/>
    <camera name="top" pos="0.35 0 1.0" xyaxes="0 -1 0 1 0 0"/>
  </worldbody>
</mujoco>
