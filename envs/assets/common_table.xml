<!-- Table, lights and the goal marker shared by the scenes (included by each scene file). -->
<mujoco>
  <visual><headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/><global offwidth="640" offheight="480"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.75 0.72 0.65" rgb2="0.7 0.67 0.6" width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.5 0 1.5" dir="0 0 -1" directional="true"/>
    <camera name="front" pos="1.5 0 0.75" xyaxes="0 1 0 -0.45 0 0.89"/>
    <geom name="table" type="plane" pos="0.6 0 0" size="0.6 0.6 0.02" material="table" rgba="1 1 1 1"/>
    <body name="goal" mocap="true" pos="0.6 0 0.2">
      <site name="goal" type="sphere" size="0.015" rgba="0 0.8 0 0.6"/>
    </body>
  </worldbody>
</mujoco>
