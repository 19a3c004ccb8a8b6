<!-- YAHMP training / evaluation scene: the Unitree G1 (29 DoF) on a flat floor.
     Physics at 0.005 s (policy at 50 Hz with decimation 4), implicitfast integrator, Newton solver
     with 10 iterations and 20 line-search iterations, pyramidal friction cones, tolerance 1e-8.
     Collisions are robot-vs-floor only: every robot collision geom has contype 0 / conaffinity 1 and
     the floor contype 1 / conaffinity 0, so robot geoms never collide with each other. -->
<mujoco model="g1_scene">
  <include file="g1.xml"/>

  <option timestep="0.005" integrator="implicitfast" solver="Newton" iterations="10" ls_iterations="20"
          cone="pyramidal" tolerance="1e-8"/>

  <statistic center="0 0 0.7" extent="1.5"/>
  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="150" elevation="-20" offwidth="1280" offheight="720"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3"
             markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light pos="0 0 3.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane" contype="1" conaffinity="0"
          condim="3" friction="0.6"/>
  </worldbody>
</mujoco>
