<!-- Pick-and-place scene: one 5 cm block and a target marker. Contacts: pads-block, block-table. -->
<mujoco model="sawyer_pick_place">
  <include file="sawyer.xml"/>
  <include file="common_table.xml"/>
  <worldbody>
    <body name="block" pos="0.6 0 0.025">
      <freejoint name="block"/>
      <geom name="block" type="box" size="0.025 0.025 0.025" mass="0.1" friction="1 0.01 0.0001" rgba="0.1 0.3 0.9 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="pad_l" geom2="block"/>
    <pair geom1="pad_r" geom2="block"/>
    <pair geom1="block" geom2="table"/>
  </contact>
  <keyframe>
    <key name="home" qpos="0 -1.18 0 2.18 0 0.57 3.3161 0.04 0.04 0.6 0 0.025 1 0 0 0"
         ctrl="0 -1.18 0 2.18 0 0.57 3.3161 0.04 0.04" mpos="0.6 0.2 0.025" mquat="1 0 0 0"/>
  </keyframe>
</mujoco>
