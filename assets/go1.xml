<!--
  Unitree Go1, mesh-free, written for MuJoCo MJX (impl="jax") from published numbers.

  Sources (docs/implementation.md lists them with the other modelling choices):
  - Body positions, masses, centres of mass and principal inertias: the MuJoCo Playground /
    Menagerie Go1 (identical numbers, which are the Unitree URDF links fused with their rotors),
    total 12.743 kg.
  - Joint ranges: the paper's Table 3 (Zhang et al., Appl. Sci. 14(19):8697, 2024) (hip +-1.047, thigh -0.663..2.967, calf -2.723..-0.838 rad).
  - Torque limits: 23.7 / 23.7 / 35.55 N m (hip / thigh / calf), the Unitree URDF effort limits.
  - Joint dynamics (docs/implementation.md, "Joint and actuator model"): armature 0.005 kg m^2 at hip
    and thigh (MuJoCo Playground; about the reflected rotor inertia 1.12e-4 * 6.33^2) and 0.01 at
    the knee (its extra 1.5:1 reduction: 2.25x), friction loss 0.3 / 0.3 / 1.0 N m (the
    hardware-validated MJX Go1 of MuJoCo Playground). No joint damping: the PD's Kd stands for it.

  Control: the actuators are plain torque motors. The PD law tau = Kp (q* - q) - Kd qdot, clipped to
  the torque limits and the motors' torque-speed curve, is computed in go1_env.py at every 0.004 s
  physics step (legged_gym's `_compute_torques`), so the torques are exact and available to the
  reward.

  Collision: only primitive spheres touch the terrain (sphere-heightfield contacts are the cheap
  pair in MJX; capsules cost about 3x more). Geom classes:
    foot  - 4 feet, r 0.023, condim 3 (friction)
    knee  - 4 knees at the calf joint, r 0.025, condim 1
    shin  - 4 mid-calf spheres, r 0.018, condim 1 (switched off by default, see go1_env.py)
    thigh - 4 mid-thigh spheres, r 0.025, condim 1 (penalised, as knees and shins)
    hip   - 4 spheres on the hip motors, r 0.046, condim 1 (penalised)
    trunk - 4 spheres under the trunk corners, r 0.05, condim 1 (a touch is a fall)
  Robot geoms have contype 0 / conaffinity 1 and the terrain contype 1 / conaffinity 0, so the
  robot never collides with itself. Visual geoms (group 1) are contype 0 / conaffinity 0.

  Contact slots (MJX only; plain MuJoCo ignores the custom numeric below): MJX's sphere-heightfield
  function returns 4 contact slots per sphere, and every slot is a row of the constraint solve
  whether it touches or not. `max_contact_points` keeps the 16 deepest slots of each condim group:
  the feet's 16 (condim 3) stay as they are, the other spheres' 64 (condim 1) become 16. A robot
  on its feet has at most 9 of those touching at once (each of the four shipped experts, 128
  randomised robots for 10 s on its training ground, every level: bench/contact_slots.py), so
  the cap drops only slots that do not touch; with 32 slots instead of 80 the env steps 23%
  faster on an H100 (docs/gpu.md, Throughput).
-->
<mujoco model="go1">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.004" integrator="Euler" iterations="1" ls_iterations="5" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>

  <custom>
    <numeric name="max_contact_points" data="16"/>
  </custom>

  <default>
    <geom contype="0" conaffinity="0" condim="1" friction="1.0 0.005 0.0001"/>
    <joint armature="0.005" damping="0" frictionloss="0.3"/>
    <motor ctrllimited="true"/>
    <default class="abduction">
      <joint axis="1 0 0" range="-1.047 1.047"/>
      <motor ctrlrange="-23.7 23.7"/>
    </default>
    <default class="hip">
      <joint axis="0 1 0" range="-0.663 2.967"/>
      <motor ctrlrange="-23.7 23.7"/>
    </default>
    <default class="knee">
      <joint axis="0 1 0" range="-2.723 -0.838" armature="0.01" frictionloss="1.0"/>
      <motor ctrlrange="-35.55 35.55"/>
    </default>
    <default class="foot">
      <geom type="sphere" size="0.023" pos="0 0 -0.213" contype="0" conaffinity="1" condim="3"
            rgba="0.1 0.1 0.1 1"/>
    </default>
    <default class="knee_col">
      <geom type="sphere" size="0.025" pos="0 0 0" contype="0" conaffinity="1" condim="1"
            rgba="0.8 0.3 0.3 0.6" group="3"/>
    </default>
    <default class="shin_col">
      <geom type="sphere" size="0.018" pos="0.02 0 -0.12" contype="0" conaffinity="1" condim="1"
            rgba="0.8 0.3 0.3 0.6" group="3"/>
    </default>
    <default class="thigh_col">
      <geom type="sphere" size="0.025" pos="-0.01 0 -0.1" contype="0" conaffinity="1" condim="1"
            rgba="0.8 0.3 0.3 0.6" group="3"/>
    </default>
    <default class="hip_col">
      <geom type="sphere" size="0.046" contype="0" conaffinity="1" condim="1"
            rgba="0.8 0.3 0.3 0.6" group="3"/>
    </default>
    <default class="trunk_col">
      <geom type="sphere" size="0.05" contype="0" conaffinity="1" condim="1"
            rgba="0.8 0.3 0.3 0.6" group="3"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" density="0" rgba="0.75 0.75 0.78 1"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 20" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"/>
    <body name="trunk" pos="0 0 0.35">
      <freejoint name="root"/>
      <inertial mass="5.204" pos="0.0223 0.002 -0.0005"
                quat="-0.00342088 0.705204 0.000106698 0.708996"
                diaginertia="0.0716565 0.0630105 0.0168101"/>
      <camera name="track" mode="trackcom" pos="0 -2.2 0.6" xyaxes="1 0 0 0 0.26 0.97"/>
      <geom name="trunk_visual" class="visual" type="box" size="0.188 0.047 0.057"/>
      <geom name="head_visual" class="visual" type="box" size="0.02 0.045 0.04" pos="0.2 0 0.005"
            rgba="0.2 0.2 0.22 1"/>
      <geom name="trunk_fl" class="trunk_col" pos="0.17 0.035 -0.005"/>
      <geom name="trunk_fr" class="trunk_col" pos="0.17 -0.035 -0.005"/>
      <geom name="trunk_rl" class="trunk_col" pos="-0.15 0.035 -0.005"/>
      <geom name="trunk_rr" class="trunk_col" pos="-0.15 -0.035 -0.005"/>

      <body name="FR_hip" pos="0.1881 -0.04675 0">
        <inertial mass="0.68" pos="-0.0049166 0.00762615 -8.865e-05"
                  quat="0.507341 0.514169 0.495027 0.482891"
                  diaginertia="0.000734064 0.000468438 0.000398719"/>
        <joint name="FR_hip_joint" class="abduction"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" pos="0 -0.045 0" quat="1 1 0 0"/>
        <geom name="FR_hip" class="hip_col" pos="0 -0.045 0"/>
        <body name="FR_thigh" pos="0 -0.08 0">
          <inertial mass="1.009" pos="-0.00304722 0.019315 -0.0305004"
                    quat="0.65243 -0.0272313 0.0775126 0.753383"
                    diaginertia="0.00478717 0.00460903 0.000709268"/>
          <joint name="FR_thigh_joint" class="hip"/>
          <geom class="visual" type="capsule" size="0.017" fromto="0 0 0 0 0 -0.213"/>
          <geom name="FR_thigh" class="thigh_col"/>
          <body name="FR_calf" pos="0 0 -0.213">
            <inertial mass="0.195862" pos="0.00429862 0.000976676 -0.146197"
                      quat="0.691246 0.00357467 0.00511118 0.722592"
                      diaginertia="0.00149767 0.00148468 3.58427e-05"/>
            <joint name="FR_calf_joint" class="knee"/>
            <geom class="visual" type="capsule" size="0.011" fromto="0 0 0 0.02 0 -0.13"/>
            <geom class="visual" type="capsule" size="0.011" fromto="0.02 0 -0.13 0 0 -0.2"/>
            <geom name="FR_knee" class="knee_col"/>
            <geom name="FR_shin" class="shin_col"/>
            <geom name="FR_foot" class="foot"/>
          </body>
        </body>
      </body>

      <body name="FL_hip" pos="0.1881 0.04675 0">
        <inertial mass="0.68" pos="-0.0049166 -0.00762615 -8.865e-05"
                  quat="0.482891 0.495027 0.514169 0.507341"
                  diaginertia="0.000734064 0.000468438 0.000398719"/>
        <joint name="FL_hip_joint" class="abduction"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" pos="0 0.045 0" quat="1 1 0 0"/>
        <geom name="FL_hip" class="hip_col" pos="0 0.045 0"/>
        <body name="FL_thigh" pos="0 0.08 0">
          <inertial mass="1.009" pos="-0.00304722 -0.019315 -0.0305004"
                    quat="0.753383 0.0775126 -0.0272313 0.65243"
                    diaginertia="0.00478717 0.00460903 0.000709268"/>
          <joint name="FL_thigh_joint" class="hip"/>
          <geom class="visual" type="capsule" size="0.017" fromto="0 0 0 0 0 -0.213"/>
          <geom name="FL_thigh" class="thigh_col"/>
          <body name="FL_calf" pos="0 0 -0.213">
            <inertial mass="0.195862" pos="0.00429862 0.000976676 -0.146197"
                      quat="0.691246 0.00357467 0.00511118 0.722592"
                      diaginertia="0.00149767 0.00148468 3.58427e-05"/>
            <joint name="FL_calf_joint" class="knee"/>
            <geom class="visual" type="capsule" size="0.011" fromto="0 0 0 0.02 0 -0.13"/>
            <geom class="visual" type="capsule" size="0.011" fromto="0.02 0 -0.13 0 0 -0.2"/>
            <geom name="FL_knee" class="knee_col"/>
            <geom name="FL_shin" class="shin_col"/>
            <geom name="FL_foot" class="foot"/>
          </body>
        </body>
      </body>

      <body name="RR_hip" pos="-0.1881 -0.04675 0">
        <inertial mass="0.68" pos="0.0049166 0.00762615 -8.865e-05"
                  quat="0.495027 0.482891 0.507341 0.514169"
                  diaginertia="0.000734064 0.000468438 0.000398719"/>
        <joint name="RR_hip_joint" class="abduction"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" pos="0 -0.045 0" quat="1 1 0 0"/>
        <geom name="RR_hip" class="hip_col" pos="0 -0.045 0"/>
        <body name="RR_thigh" pos="0 -0.08 0">
          <inertial mass="1.009" pos="-0.00304722 0.019315 -0.0305004"
                    quat="0.65243 -0.0272313 0.0775126 0.753383"
                    diaginertia="0.00478717 0.00460903 0.000709268"/>
          <joint name="RR_thigh_joint" class="hip"/>
          <geom class="visual" type="capsule" size="0.017" fromto="0 0 0 0 0 -0.213"/>
          <geom name="RR_thigh" class="thigh_col"/>
          <body name="RR_calf" pos="0 0 -0.213">
            <inertial mass="0.195862" pos="0.00429862 0.000976676 -0.146197"
                      quat="0.691246 0.00357467 0.00511118 0.722592"
                      diaginertia="0.00149767 0.00148468 3.58427e-05"/>
            <joint name="RR_calf_joint" class="knee"/>
            <geom class="visual" type="capsule" size="0.011" fromto="0 0 0 0.02 0 -0.13"/>
            <geom class="visual" type="capsule" size="0.011" fromto="0.02 0 -0.13 0 0 -0.2"/>
            <geom name="RR_knee" class="knee_col"/>
            <geom name="RR_shin" class="shin_col"/>
            <geom name="RR_foot" class="foot"/>
          </body>
        </body>
      </body>

      <body name="RL_hip" pos="-0.1881 0.04675 0">
        <inertial mass="0.68" pos="0.0049166 -0.00762615 -8.865e-05"
                  quat="0.514169 0.507341 0.482891 0.495027"
                  diaginertia="0.000734064 0.000468438 0.000398719"/>
        <joint name="RL_hip_joint" class="abduction"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" pos="0 0.045 0" quat="1 1 0 0"/>
        <geom name="RL_hip" class="hip_col" pos="0 0.045 0"/>
        <body name="RL_thigh" pos="0 0.08 0">
          <inertial mass="1.009" pos="-0.00304722 -0.019315 -0.0305004"
                    quat="0.753383 0.0775126 -0.0272313 0.65243"
                    diaginertia="0.00478717 0.00460903 0.000709268"/>
          <joint name="RL_thigh_joint" class="hip"/>
          <geom class="visual" type="capsule" size="0.017" fromto="0 0 0 0 0 -0.213"/>
          <geom name="RL_thigh" class="thigh_col"/>
          <body name="RL_calf" pos="0 0 -0.213">
            <inertial mass="0.195862" pos="0.00429862 0.000976676 -0.146197"
                      quat="0.691246 0.00357467 0.00511118 0.722592"
                      diaginertia="0.00149767 0.00148468 3.58427e-05"/>
            <joint name="RL_calf_joint" class="knee"/>
            <geom class="visual" type="capsule" size="0.011" fromto="0 0 0 0.02 0 -0.13"/>
            <geom class="visual" type="capsule" size="0.011" fromto="0.02 0 -0.13 0 0 -0.2"/>
            <geom name="RL_knee" class="knee_col"/>
            <geom name="RL_shin" class="shin_col"/>
            <geom name="RL_foot" class="foot"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="FR_hip" joint="FR_hip_joint" class="abduction"/>
    <motor name="FR_thigh" joint="FR_thigh_joint" class="hip"/>
    <motor name="FR_calf" joint="FR_calf_joint" class="knee"/>
    <motor name="FL_hip" joint="FL_hip_joint" class="abduction"/>
    <motor name="FL_thigh" joint="FL_thigh_joint" class="hip"/>
    <motor name="FL_calf" joint="FL_calf_joint" class="knee"/>
    <motor name="RR_hip" joint="RR_hip_joint" class="abduction"/>
    <motor name="RR_thigh" joint="RR_thigh_joint" class="hip"/>
    <motor name="RR_calf" joint="RR_calf_joint" class="knee"/>
    <motor name="RL_hip" joint="RL_hip_joint" class="abduction"/>
    <motor name="RL_thigh" joint="RL_thigh_joint" class="hip"/>
    <motor name="RL_calf" joint="RL_calf_joint" class="knee"/>
  </actuator>

  <keyframe>
    <!-- legged_gym / walk-these-ways Go1 default pose: hips +-0.1 (feet outward), thighs 0.8 front /
         1.0 rear, calves -1.5; trunk at 0.35 m, about 1.5 cm above its standing height. -->
    <key name="home" qpos="0 0 0.35 1 0 0 0
                           -0.1 0.8 -1.5  0.1 0.8 -1.5  -0.1 1.0 -1.5  0.1 1.0 -1.5"/>
  </keyframe>
</mujoco>
