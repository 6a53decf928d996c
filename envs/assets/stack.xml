<!-- Stacking scene: block_a (picked) goes on block_b. Contacts: pads-block_a, blocks-table, block_a-block_b. -->
<mujoco model="sawyer_stack">
  <include file="sawyer.xml"/>
  <include file="common_table.xml"/>
  <worldbody>
    <body name="block_a" pos="0.6 0 0.025">
      <freejoint name="block_a"/>
      <geom name="block_a" type="box" size="0.025 0.025 0.025" mass="0.1" friction="1 0.01 0.0001" rgba="0.1 0.3 0.9 1"/>
    </body>
    <body name="block_b" pos="0.6 0.2 0.025">
      <freejoint name="block_b"/>
      <geom name="block_b" type="box" size="0.025 0.025 0.025" mass="0.1" friction="1 0.01 0.0001" rgba="0.9 0.5 0.1 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="pad_l" geom2="block_a"/>
    <pair geom1="pad_r" geom2="block_a"/>
    <pair geom1="block_a" geom2="table"/>
    <pair geom1="block_b" geom2="table"/>
    <pair geom1="block_a" geom2="block_b"/>
  </contact>
  <keyframe>
    <key name="home" qpos="0 -1.18 0 2.18 0 0.57 3.3161 0.04 0.04 0.6 0 0.025 1 0 0 0 0.6 0.2 0.025 1 0 0 0"
         ctrl="0 -1.18 0 2.18 0 0.57 3.3161 0.04 0.04" mpos="0.6 0.2 0.075" mquat="1 0 0 0"/>
  </keyframe>
</mujoco>
