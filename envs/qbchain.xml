<!--
  qbchain pick-and-drop: a Yaw-Pitch-Pitch-Pitch chain of qbmove cubes on a table, a soft cube to
  pick, an open box to drop it into.

  Dimensions and limits (qbrobotics' published qbmove data, as summarised for this project):
    - qbmove cube: 66 mm edge, ~0.6 kg, output shaft range +-2.876 rad, a few N.m of torque.
  Everything else (link lengths, finger geometry, object, box) is this project's own design.

  Frames: world z up, the table is the plane z = 0, the arm's base sits at the origin. Joint 1 is a
  vertical yaw axis; joints 2-3 are horizontal pitch axes (positive angle bends the arm down); joint 4
  is the last cube's shaft, driving one finger against a finger fixed to that cube.

  Collisions: every geom has contype = conaffinity = 0 and only the explicit pairs in <contact> are
  checked, so MJX evaluates 10 narrow-phase pairs per step instead of all geom pairs.
  MJX narrow phase supports box-box and plane-box (not cylinder-box), hence boxes everywhere.
-->
<mujoco model="qbchain_pick_drop">
  <compiler angle="radian" autolimits="true"/>

  <!-- Few solver iterations keep MJX fast; implicitfast is stable with the joint damping below.
       nativeccd="disable" only tells MuJoCo Warp to collide boxes with its box-box primitive, the
       algorithm of MuJoCo C's mjc_BoxBox, rather than its general convex (GJK/EPA) path: MuJoCo C
       and MJX's JAX physics step bit-identically with or without it (they ignore it for boxes),
       and Warp then follows MuJoCo C to float32 round-off (tests/test_mjx_impl.py). -->
  <option timestep="0.005" iterations="5" ls_iterations="6" integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable" nativeccd="disable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.8 0.76" rgb2="0.74 0.72 0.68"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
    <material name="qbmove" rgba="0.15 0.15 0.17 1"/>
    <material name="flange" rgba="0.75 0.75 0.78 1"/>
    <material name="finger" rgba="0.85 0.45 0.1 1"/>
    <material name="object" rgba="0.2 0.6 0.9 1"/>
    <material name="box" rgba="0.55 0.38 0.22 1"/>
  </asset>

  <default>
    <geom contype="0" conaffinity="0" friction="1 0.005 0.0001"/>
    <!-- Damping and armature stand in for the qbmove's gearbox and elastic transmission. -->
    <joint damping="1.0" armature="0.01" range="-2.876 2.876"/>
    <!-- kp, forcerange: a stiff setting of the qbmove, torque within its few N.m. -->
    <position kp="30" forcerange="-4 4" ctrlrange="-2.876 2.876"/>
    <default class="wall">
      <geom type="box" material="box" mass="0"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 1.2" dir="0 0 -1" diffuse="0.5 0.5 0.5"/>
    <geom name="table" type="plane" size="0.6 0.6 0.01" material="table" friction="0.8 0.005 0.0001"/>
    <camera name="front" pos="0.62 -0.42 0.42" xyaxes="0.56 0.83 0 -0.36 0.24 0.9"/>
    <camera name="top" pos="0.14 0.1 0.9" xyaxes="1 0 0 0 1 0"/>

    <!-- cube 1 on the table, its shaft (joint 1) turns everything above it about z -->
    <geom name="cube1" type="box" size="0.033 0.033 0.033" pos="0 0 0.033" material="qbmove" mass="0"/>
    <body name="yaw" pos="0 0 0.066">
      <joint name="j1_yaw" axis="0 0 1"/>
      <!-- cube 2 stands on cube 1's flange; its shaft is joint 2 -->
      <geom name="cube2" type="box" size="0.033 0.033 0.033" pos="0 0 0.034" material="qbmove" mass="0.6"/>
      <body name="upper" pos="0 0 0.034">
        <joint name="j2_pitch" axis="0 1 0"/>
        <geom name="link2" type="box" size="0.045 0.036 0.006" pos="0.06 0 0" material="flange" mass="0.05"/>
        <body name="fore" pos="0.12 0 0">
          <joint name="j3_pitch" axis="0 1 0"/>
          <geom name="cube3" type="box" size="0.033 0.033 0.033" material="qbmove" mass="0.6"/>
          <geom name="link3" type="box" size="0.03 0.036 0.006" pos="0.07 0 0" material="flange" mass="0.05"/>
          <!-- cube 4 at the wrist, pitched 0.4 rad back so the fingers hang near vertical over the
               middle of the cube region; fingers hang below it (-z of this frame) -->
          <body name="hand" pos="0.12 0 0" euler="0 -0.4 0">
            <geom name="cube4" type="box" size="0.033 0.033 0.033" material="qbmove" mass="0.6"/>
            <geom name="finger_fixed" type="box" size="0.004 0.02 0.026" pos="0.030 0 -0.059"
                  material="finger" mass="0.02" friction="1.5 0.01 0.0001"/>
            <site name="grasp" pos="0.0085 0 -0.068" size="0.004" rgba="1 0 0 0.5"/>
            <body name="finger" pos="-0.030 0 -0.033">
              <!-- axis -y: a positive angle swings the finger toward the fixed one (closes) -->
              <joint name="j4_finger" axis="0 -1 0" range="-0.5 0.6" damping="0.05" armature="0.002"/>
              <geom name="finger_moving" type="box" size="0.004 0.02 0.026" pos="0 0 -0.026"
                    material="finger" mass="0.02" friction="1.5 0.01 0.0001"/>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- the soft cube: 35 mm foam block, compliant contacts (solref time constant 0.01 s) -->
    <body name="object" pos="0.2 0 0.0175">
      <freejoint name="object"/>
      <geom name="object" type="box" size="0.0175 0.0175 0.0175" material="object" mass="0.03"
            solref="0.01 1" solimp="0.9 0.95 0.002" friction="1.2 0.01 0.0001"/>
    </body>

    <!-- the open box: 5 thin plates, 100 mm inside, 50 mm walls -->
    <body name="box" pos="0 0.22 0">
      <geom name="box_floor" class="wall" size="0.055 0.055 0.003" pos="0 0 0.003"/>
      <geom name="box_wall_px" class="wall" size="0.004 0.055 0.025" pos="0.054 0 0.025"/>
      <geom name="box_wall_nx" class="wall" size="0.004 0.055 0.025" pos="-0.054 0 0.025"/>
      <geom name="box_wall_py" class="wall" size="0.05 0.004 0.025" pos="0 0.054 0.025"/>
      <geom name="box_wall_ny" class="wall" size="0.05 0.004 0.025" pos="0 -0.054 0.025"/>
    </body>
  </worldbody>

  <contact>
    <pair geom1="object" geom2="table"/>
    <pair geom1="object" geom2="finger_fixed" condim="4"/>
    <pair geom1="object" geom2="finger_moving" condim="4"/>
    <pair geom1="object" geom2="box_floor"/>
    <pair geom1="object" geom2="box_wall_px"/>
    <pair geom1="object" geom2="box_wall_nx"/>
    <pair geom1="object" geom2="box_wall_py"/>
    <pair geom1="object" geom2="box_wall_ny"/>
    <pair geom1="finger_fixed" geom2="table"/>
    <pair geom1="finger_moving" geom2="table"/>
  </contact>

  <actuator>
    <position name="a1_yaw" joint="j1_yaw"/>
    <position name="a2_pitch" joint="j2_pitch"/>
    <position name="a3_pitch" joint="j3_pitch"/>
    <position name="a4_finger" joint="j4_finger" kp="2" forcerange="-1 1" ctrlrange="-0.5 0.6"/>
  </actuator>
</mujoco>
