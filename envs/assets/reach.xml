<!-- Reach scene: the arm, the table and a goal point (a mocap marker, no contacts). -->
<mujoco model="sawyer_reach">
  <include file="sawyer.xml"/>
  <include file="common_table.xml"/>
  <keyframe>
    <key name="home" qpos="0 -1.18 0 2.18 0 0.57 3.3161 0.04 0.04"
         ctrl="0 -1.18 0 2.18 0 0.57 3.3161 0.04 0.04" mpos="0.6 0 0.2" mquat="1 0 0 0"/>
  </keyframe>
</mujoco>
