"""The tabletop scene (MJCF), kept as a Python string so that it ships in every wheel.

``python -c "from steermap_export.sim.scene import SCENE_XML; print(SCENE_XML)" > tabletop.xml``
writes it out (e.g. for ``python -m mujoco.viewer --mjcf tabletop.xml``).
"""

SCENE_XML = """\
<!-- steermap tabletop: a mocap end effector, one cube, one target pad.
     Rendered by one 64x64 camera; shadows and offscreen multisampling are off
     (the default 4096^2 shadow map makes a 64x64 frame ~200x slower). -->
<mujoco model="steermap_tabletop">
  <compiler angle="radian"/>
  <option timestep="0.005" gravity="0 0 -9.81"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="64" offheight="64"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <default>
    <geom solref="0.01 1" friction="1 0.005 0.0001"/>
  </default>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true" castshadow="false"/>
    <geom name="table" type="plane" size="0.4 0.4 0.01" rgba="0.55 0.45 0.35 1"/>
    <camera name="front" pos="0 -0.33 0.42" xyaxes="1 0 0 0 0.707 0.707" fovy="60"/>
    <geom name="pad" type="cylinder" size="0.04 0.001" pos="-0.1 0.1 0.001" rgba="0.2 0.8 0.2 1"
          contype="0" conaffinity="0"/>
    <body name="ee" mocap="true" pos="0 0 0.25">
      <geom name="ee_palm" type="box" size="0.03 0.01 0.006" pos="0 0 0.02" rgba="0.2 0.3 0.9 1"
            contype="0" conaffinity="0"/>
      <geom name="ee_finger_l" type="box" size="0.004 0.008 0.015" pos="-0.025 0 0.0" rgba="0.2 0.3 0.9 1"
            contype="0" conaffinity="0"/>
      <geom name="ee_finger_r" type="box" size="0.004 0.008 0.015" pos="0.025 0 0.0" rgba="0.2 0.3 0.9 1"
            contype="0" conaffinity="0"/>
    </body>
    <body name="cube" pos="0.1 0.1 0.02">
      <freejoint name="cube_joint"/>
      <geom name="cube_geom" type="box" size="0.02 0.02 0.02" rgba="0.9 0.2 0.2 1" mass="0.05"/>
    </body>
  </worldbody>
</mujoco>
"""
