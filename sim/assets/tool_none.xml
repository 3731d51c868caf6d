<!-- empty tool: the default content of the virtual file tool.xml included in the gripper body
     (MuJoCo refuses an empty include, so it holds an invisible, non-colliding marker site) -->
<mujoco>
  <site name="tool_mount" pos="0.135 0 0" size="0.001" group="5"/>
</mujoco>
