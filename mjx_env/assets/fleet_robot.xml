<!-- One Pioneer-3AT-like robot with a lift + two-finger gripper, three objects and
     three destination zones, for MuJoCo MJX (mujoco 3.17).

     Simplifications (documented in mjx_env/world.py):
       * the skid-steer base is kinematic-ish: planar slide x / slide y / hinge yaw joints
         driven by velocity actuators (the controller maps (v, omega) to world-frame
         velocities with the true heading, i.e. non-holonomic unicycle motion);
       * the base has no collision geometry; only the fingers touch objects and only
         objects touch the floor (contype/conaffinity bits below);
       * holding an object is real physics: two position-controlled sliding fingers with
         limited force squeeze it and friction carries its weight.
     Collision bits: floor ct=1 ca=0; fingers ct=2 ca=0; object floor-geoms ca=1,
     object grip-geoms ca=2, objects ct=0 (no object-object contacts).
     The balls' free joints carry a little damping: rolling resistance of the lab floor
     (without it a released ball rolls away and a healthy put_down reads as a failure).
     The fingers are taller (half-height 0.07) than the first design: soft contacts let a
     held small ball creep down ~1 cm/s, and it fell out below the fingers during a carry
     (12 of 16 healthy small-ball fetch-and-place runs failed; with taller fingers 3 of 16).
     Stiffer finger contacts (solimp 0.95 0.99) helped too but made MJX and C MuJoCo
     disagree by 2 cm on a held ball, so they are not used. Instead impratio="3" makes the friction
     constraints three times harder than the normal ones (MuJoCo's remedy for grasp creep): a held
     object creeps ~3 mm/s instead of ~1 cm/s, so no ball falls out during a 12 s carry (with
     impratio 1 both balls fell out after ~9 s, the cause of most put_down failures of healthy robots).
     Higher is less stable with pyramidal cones: at 5, 2 of 128 MJX pin grasps (random offsets and
     yaws) were lost, one flung away; at 3 none of 128 per class; 20 diverged. -->
<mujoco model="fleet_robot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast" iterations="4" ls_iterations="8" cone="pyramidal" impratio="3">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" friction="1.0 0.005 0.0001" solref="0.02 1" solimp="0.9 0.95 0.001"/>
    <joint damping="0"/>
  </default>
  <visual><global offwidth="64" offheight="48"/></visual>
  <asset>
    <material name="mat_floor" rgba="0.8 0.8 0.8 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.1" contype="1" conaffinity="0" material="mat_floor"/>
    <site name="zone_Z1" pos="-1.0 1.2 0.001" size="0.25" type="sphere" rgba="0 1 0 0.3"/>
    <site name="zone_Z2" pos="-1.0 -1.2 0.001" size="0.25" type="sphere" rgba="0 0 1 0.3"/>
    <site name="zone_Z3" pos="0.0 2.0 0.001" size="0.25" type="sphere" rgba="1 0 0 0.3"/>

    <body name="base" pos="0 0 0">
      <joint name="base_x" type="slide" axis="1 0 0" damping="1"/>
      <joint name="base_y" type="slide" axis="0 1 0" damping="1"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" damping="1"/>
      <geom name="chassis" type="box" size="0.25 0.2 0.1" pos="0 0 0.18" mass="25" rgba="0.7 0.1 0.1 1"/>
      <site name="odom" pos="0 0 0.18"/>
      <camera name="rgbd" pos="0.2 0 0.4" xyaxes="0 -1 0 0.3 0 1" resolution="64 48"/>
      <body name="carriage" pos="0.35 0 0">
        <joint name="lift" type="slide" axis="0 0 1" range="0 0.45" damping="20"/>
        <geom name="carriage" type="box" size="0.02 0.18 0.03" pos="-0.08 0 0" mass="0.5" rgba="0.2 0.2 0.2 1"/>
        <site name="grip_center" pos="0 0 0"/>
        <body name="finger_l" pos="0 0 0">
          <joint name="finger_l" type="slide" axis="0 1 0" range="0 0.16" damping="8"/>
          <geom name="finger_l" type="box" size="0.06 0.01 0.07" pos="0 0.01 0" mass="0.1" contype="2" friction="1.2 0.005 0.0001" rgba="0.3 0.3 0.9 1"/>
          <site name="touch_l" type="box" size="0.062 0.014 0.072" pos="0 0.01 0"/>
        </body>
        <body name="finger_r" pos="0 0 0">
          <joint name="finger_r" type="slide" axis="0 -1 0" range="0 0.16" damping="8"/>
          <geom name="finger_r" type="box" size="0.06 0.01 0.07" pos="0 -0.01 0" mass="0.1" contype="2" friction="1.2 0.005 0.0001" rgba="0.3 0.3 0.9 1"/>
          <site name="touch_r" type="box" size="0.062 0.014 0.072" pos="0 -0.01 0"/>
        </body>
      </body>
    </body>

    <!-- objects: slot 0 pin (capsule neck on a flat box foot), slot 1 beach ball, slot 2 small ball -->
    <body name="obj_pin" pos="1.5 0 0">
      <freejoint name="obj_pin"/>
      <geom name="pin_foot" type="box" size="0.04 0.04 0.01" pos="0 0 0.01" mass="0.15" conaffinity="1"/>
      <geom name="pin_neck" type="capsule" size="0.03 0.07" pos="0 0 0.12" mass="0.1" conaffinity="2" rgba="1 1 1 1"/>
    </body>
    <body name="obj_beach_ball" pos="1.5 1 0.1">
      <joint name="obj_beach_ball" type="free" damping="0.01"/>
      <geom name="beach_ball" type="sphere" size="0.1" mass="0.15" conaffinity="3" rgba="1 0.8 0 1"/>
    </body>
    <body name="obj_small_ball" pos="1.5 -1 0.035">
      <joint name="obj_small_ball" type="free" damping="0.01"/>
      <geom name="small_ball" type="sphere" size="0.035" mass="0.1" conaffinity="3" rgba="0 0.6 1 1"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="drive_x" joint="base_x" kv="2000" ctrlrange="-1 1"/>
    <velocity name="drive_y" joint="base_y" kv="2000" ctrlrange="-1 1"/>
    <velocity name="drive_yaw" joint="base_yaw" kv="500" ctrlrange="-2 2"/>
    <position name="lift" joint="lift" kp="3000" kv="150" ctrlrange="0 0.45"/>
    <position name="finger_l" joint="finger_l" kp="600" kv="10" ctrlrange="0 0.16" forcerange="-15 15"/>
    <position name="finger_r" joint="finger_r" kp="600" kv="10" ctrlrange="0 0.16" forcerange="-15 15"/>
  </actuator>

  <sensor>
    <touch name="touch_l" site="touch_l"/>
    <touch name="touch_r" site="touch_r"/>
    <jointvel name="v_x" joint="base_x"/>
    <jointvel name="v_y" joint="base_y"/>
    <jointvel name="v_yaw" joint="base_yaw"/>
    <jointpos name="q_finger_l" joint="finger_l"/>
    <jointpos name="q_finger_r" joint="finger_r"/>
  </sensor>
</mujoco>
