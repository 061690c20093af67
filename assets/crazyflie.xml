<!--
  Crazyflie 2.1 Brushless-class quadrotor for se3gym's quad_sim.

  Figures (RotorPy's Crazyflie 2.1 Brushless parameter set, from Grafe et al. 2026 / Folk 2026):
    mass                      m    = 0.044 kg
    principal inertia         J    = diag(3.3, 3.6, 5.9)e-5 kg m^2
    arm length                l    = 0.043 m, rotors at (+-0.0304, +-0.0304, 0) m (X layout, 0.043/sqrt 2)
    thrust coefficient        k_f  = 4.052e-8 N/(rad/s)^2        (rotor thrust f_i = k_f w_i^2)
    yaw-moment coefficient    k_m  = 7.8e-10 N m/(rad/s)^2       (reaction torque k_m w_i^2)
    rotor speed               0 .. 3100 rad/s  -> rotor thrust 0 .. k_f 3100^2 = 0.3893972 N
    motor time constant       tau  = 0.05 s (first order, on rotor speed)
    hover rotor speed         sqrt(m g / (4 k_f)) = 1632 rad/s; thrust-to-weight 3.6
  MuJoCo Menagerie's Crazyflie 2 limits (thrust 0.35 N, moments 1e-5 N m) are not used.

  Actuation: each rotor is a <general> actuator at its own site, ctrl = rotor thrust f_i [N].
  gear = (0 0 1 0 0 s_i k_m/k_f) applies the thrust along the site's (= body) z axis and the
  rotor's reaction torque s_i (k_m/k_f) f_i = s_i k_m w_i^2 about body z, with
  k_m/k_f = 7.8e-10 / 4.052e-8 = 0.0192497532 m.
  s_i = +1: the rotor spins clockwise seen from above (reaction torque on the body +z);
  s_i = -1: counter-clockwise. Rotors 0, 2 (front-left, back-right) spin counter-clockwise, rotors 1, 3
  (back-left, front-right) clockwise, as on the Crazyflie (M4/M2 CCW, M1/M3 CW).
  The motor lag and the rotor-speed limits are simulated by quad_sim.flight on rotor speeds
  (w_dot = (w_cmd - w) / tau, w in [omega_min, omega_max]); the figures live in <custom> below so
  that quad_sim.Quadrotor reads every parameter from this one file.
  Body frame: origin at the centre of mass, x forward, z along thrust; rotor plane at z = 0.
  Geoms of the vehicle carry no mass (the <inertial> element sets it); only cf_collision collides.
-->
<mujoco model="crazyflie_brushless">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler"/>

  <custom>
    <numeric name="cf_k_f" data="4.052e-8"/>
    <numeric name="cf_k_m" data="7.8e-10"/>
    <numeric name="cf_omega_max" data="3100"/>
    <numeric name="cf_omega_min" data="0"/>
    <numeric name="cf_tau_motor" data="0.05"/>
  </custom>

  <visual>
    <global offwidth="800" offheight="600"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>

  <asset>
    <!-- the floor: 0.5 m squares with darker edges, so a frame shows scale -->
    <texture name="floor_grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.82" rgb2="0.74 0.74 0.74"
             mark="edge" markrgb="0.55 0.55 0.55" width="256" height="256"/>
    <material name="floor_grid" texture="floor_grid" texrepeat="1 1" texuniform="true" reflectance="0"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.62 0.72 0.85" rgb2="0.95 0.96 0.98" width="64" height="64"/>
  </asset>

  <default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" mass="0"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true" castshadow="false"/>
    <geom name="floor" type="plane" size="20 20 0.05" material="floor_grid" friction="1 0.005 0.0001"/>

    <body name="cf" pos="0 0 1">
      <freejoint name="cf_root"/>
      <inertial pos="0 0 0" mass="0.044" diaginertia="3.3e-5 3.6e-5 5.9e-5"/>
      <!-- collision: the frame and rotor guards as one flat box, 0.1 m x 0.1 m x 0.024 m -->
      <geom name="cf_collision" type="box" size="0.05 0.05 0.012" mass="0" rgba="0 0 0 0" group="3"/>
      <geom class="visual" type="box" size="0.016 0.016 0.006" rgba="0.15 0.15 0.15 1"/>
      <geom class="visual" type="capsule" fromto="0 0 0 0.0304 0.0304 0" size="0.003" rgba="0.3 0.3 0.3 1"/>
      <geom class="visual" type="capsule" fromto="0 0 0 -0.0304 0.0304 0" size="0.003" rgba="0.3 0.3 0.3 1"/>
      <geom class="visual" type="capsule" fromto="0 0 0 -0.0304 -0.0304 0" size="0.003" rgba="0.3 0.3 0.3 1"/>
      <geom class="visual" type="capsule" fromto="0 0 0 0.0304 -0.0304 0" size="0.003" rgba="0.3 0.3 0.3 1"/>
      <geom class="visual" type="cylinder" pos="0.0304 0.0304 0.004" size="0.022 0.001" rgba="0.9 0.2 0.2 0.6"/>
      <geom class="visual" type="cylinder" pos="-0.0304 0.0304 0.004" size="0.022 0.001" rgba="0.2 0.2 0.9 0.6"/>
      <geom class="visual" type="cylinder" pos="-0.0304 -0.0304 0.004" size="0.022 0.001" rgba="0.2 0.2 0.9 0.6"/>
      <geom class="visual" type="cylinder" pos="0.0304 -0.0304 0.004" size="0.022 0.001" rgba="0.9 0.2 0.2 0.6"/>
      <site name="rotor0" pos="0.0304 0.0304 0"/>
      <site name="rotor1" pos="-0.0304 0.0304 0"/>
      <site name="rotor2" pos="-0.0304 -0.0304 0"/>
      <site name="rotor3" pos="0.0304 -0.0304 0"/>
    </body>
  </worldbody>

  <actuator>
    <general name="thrust0" site="rotor0" gear="0 0 1 0 0 -0.0192497532" ctrlrange="0 0.3893972"/>
    <general name="thrust1" site="rotor1" gear="0 0 1 0 0 0.0192497532" ctrlrange="0 0.3893972"/>
    <general name="thrust2" site="rotor2" gear="0 0 1 0 0 -0.0192497532" ctrlrange="0 0.3893972"/>
    <general name="thrust3" site="rotor3" gear="0 0 1 0 0 0.0192497532" ctrlrange="0 0.3893972"/>
  </actuator>
</mujoco>
