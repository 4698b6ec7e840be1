<?xml version="1.0"?>
<!--
  GTMax-class unmanned helicopter (Yamaha RMax airframe) for visavoid.

  A rigid body whose main and tail rotors are forces and moments in
  <external_reactions>, computed in <flight_control> from normalised controls:

    controls -> servo lags (first order) -> rotor:
      thrust T (collective, density, rotor speed) through an inflow lag,
      tip-path-plane flapping a1 (longitudinal, + forward) and b1 (lateral,
      + right) as first-order lags with the body-rate coupling of the hybrid
      rotor-body model (a1_ss = A*lon + tau_f*q, b1_ss = B*lat - tau_f*p),
      hub moment K_beta*flap, thrust tilt T*flap, heave damping,
      main-rotor torque Q = Q0*(T/T0)^1.5 and a tail rotor (side force, yaw
      moment) on the pedal;
    fuselage drag (quadratic) and hover translational/yaw damping in <aerodynamics>.

  Sign conventions: body FRD. lon-cyclic +1 = stick forward (disc forward, nose
  down, +X force); lat-cyclic +1 = stick right (disc right, +Y, roll right);
  pedal +1 = more tail-rotor thrust (tail pushed right, nose left); main rotor
  turns counter-clockwise seen from above, so its torque yaws the body nose right.

  Every number carries its unit and its source. "engineering estimate" means:
  chosen by the visavoid authors from rotorcraft first principles and the public
  figures below, not identified from flight data.
  Public figures: GTMax gross weight ~157 lb and main-rotor diameter 10.2 ft
  (Watanabe et al., the seed paper, Sec. VI.A); main-rotor speed ~850 rpm
  (Yamaha RMax public specification).
  Inertias Ixx/Iyy/Izz = 2/6/5 slug*ft^2: engineering estimate (visavoid
  prototype, DESIGN.md "The vehicle model").
-->
<fdm_config name="gtmax" version="2.0" release="ALPHA"
    xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
    xsi:noNamespaceSchemaLocation="http://jsbsim.sourceforge.net/JSBSim.xsd">

  <fileheader>
    <author>visavoid</author>
    <filecreationdate>2026-12-13</filecreationdate>
    <version>1.0</version>
    <description>GTMax-class unmanned helicopter: rigid body, rotor as external forces and moments</description>
  </fileheader>

  <metrics>
    <!-- main-rotor disc: pi * (10.2 ft / 2)^2 = 81.7 ft^2 (seed paper, Sec. VI.A) -->
    <wingarea unit="FT2"> 81.7 </wingarea>
    <!-- main-rotor diameter 10.2 ft (seed paper, Sec. VI.A) -->
    <wingspan unit="FT"> 10.2 </wingspan>
    <!-- blade chord 0.58 ft: engineering estimate (not used by any function) -->
    <chord unit="FT"> 0.58 </chord>
    <!-- no tail surfaces are modelled (their drag is in the fuselage drag): 0 = unused -->
    <htailarea unit="FT2"> 0 </htailarea>
    <htailarm unit="FT"> 0 </htailarm>
    <vtailarea unit="FT2"> 0 </vtailarea>
    <vtailarm unit="FT"> 0 </vtailarm>
    <!-- all reference points at the CG (structural origin): engineering estimate -->
    <location name="AERORP" unit="IN"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
    <location name="EYEPOINT" unit="IN"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
    <location name="VRP" unit="IN"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
  </metrics>

  <mass_balance>
    <!-- engineering estimate (DESIGN.md prototype) -->
    <ixx unit="SLUG*FT2"> 2.0 </ixx>
    <iyy unit="SLUG*FT2"> 6.0 </iyy>
    <izz unit="SLUG*FT2"> 5.0 </izz>
    <ixy unit="SLUG*FT2"> 0 </ixy>
    <ixz unit="SLUG*FT2"> 0 </ixz>
    <iyz unit="SLUG*FT2"> 0 </iyz>
    <!-- 157 lb gross weight (seed paper, Sec. VI.A) -->
    <emptywt unit="LBS"> 157.0 </emptywt>
    <location name="CG" unit="IN"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
  </mass_balance>

  <ground_reactions>
    <!-- Skids: four contact points, 36 in x 28 in footprint, 22 in below the CG:
         engineering estimate from RMax photographs. Spring 1000 lbf/ft per point
         (static deflection ~0.04 ft) and damping 60 lbf/(ft/s) per point (about
         critical for a quarter of the mass): engineering estimate. Friction
         coefficients of skids on grass 0.8 static / 0.5 dynamic: engineering estimate. -->
    <contact type="STRUCTURE" name="SKID_LF">
      <location unit="IN"> <x> -18 </x> <y> -14 </y> <z> -22 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="LBS/FT"> 1000 </spring_coeff>
      <damping_coeff unit="LBS/FT/SEC"> 60 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="SKID_RF">
      <location unit="IN"> <x> -18 </x> <y> 14 </y> <z> -22 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="LBS/FT"> 1000 </spring_coeff>
      <damping_coeff unit="LBS/FT/SEC"> 60 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="SKID_LA">
      <location unit="IN"> <x> 18 </x> <y> -14 </y> <z> -22 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="LBS/FT"> 1000 </spring_coeff>
      <damping_coeff unit="LBS/FT/SEC"> 60 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="SKID_RA">
      <location unit="IN"> <x> 18 </x> <y> 14 </y> <z> -22 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="LBS/FT"> 1000 </spring_coeff>
      <damping_coeff unit="LBS/FT/SEC"> 60 </damping_coeff>
    </contact>
    <!-- Structure contacts so that a crashed or rolled-over vehicle rests on the
         ground instead of sinking through it: rotor hub 30 in above the CG, nose
         30 in ahead, tail-rotor hub 74 in aft (6.2 ft tail arm): engineering
         estimate. Springs 300 lbf/ft, dampers 20 lbf/(ft/s): soft enough that the
         rotational contact modes stay below ~45 rad/s (stable at 120 Hz):
         engineering estimate. -->
    <contact type="STRUCTURE" name="ROTOR_HUB">
      <location unit="IN"> <x> 0 </x> <y> 0 </y> <z> 30 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="LBS/FT"> 300 </spring_coeff>
      <damping_coeff unit="LBS/FT/SEC"> 20 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="NOSE">
      <location unit="IN"> <x> -30 </x> <y> 0 </y> <z> 0 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="LBS/FT"> 300 </spring_coeff>
      <damping_coeff unit="LBS/FT/SEC"> 20 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="TAIL">
      <location unit="IN"> <x> 74 </x> <y> 0 </y> <z> 0 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="LBS/FT"> 300 </spring_coeff>
      <damping_coeff unit="LBS/FT/SEC"> 20 </damping_coeff>
    </contact>
  </ground_reactions>

  <flight_control name="gtmax-rotor">
    <!-- inputs written by the simulator's controller (declared so they exist) -->
    <property value="0"> fcs/collective-cmd-norm </property>   <!-- -1..1 -->
    <property value="0"> fcs/lon-cyclic-cmd-norm </property>   <!-- -1..1, + stick forward -->
    <property value="0"> fcs/lat-cyclic-cmd-norm </property>   <!-- -1..1, + stick right -->
    <property value="0"> fcs/pedal-cmd-norm </property>        <!-- -1..1, + more tail thrust -->
    <property value="0"> fcs/rotor-engage-cmd </property>      <!-- 0 off, 1 on (armed) -->
    <!-- Lag bandwidths, rad/s. Properties (not constants) so that the simulator can
         settle every lag exactly before a flight (set to 2/dt for a few run_ic calls,
         then restore); the flying values and their sources are these: -->
    <!-- servo bandwidth 25 rad/s on all four controls: engineering estimate (DESIGN.md prototype) -->
    <property value="25.0"> fcs/servo-bw-rad_sec </property>
    <!-- rotor speed spool-up, time constant 0.5 s: engineering estimate -->
    <property value="2.0"> fcs/rotor-spool-bw-rad_sec </property>
    <!-- inflow (thrust) lag 20 rad/s: engineering estimate (momentum-theory inflow
         time constant ~0.04 s for a 10 ft rotor) -->
    <property value="20.0"> fcs/inflow-bw-rad_sec </property>
    <!-- flapping (tip-path-plane) lag 1/tau_f = 20 rad/s, tau_f = 0.05 s: engineering
         estimate in the range identified for small helicopters (Mettler, Tischler,
         Kanade, "System identification of small-size unmanned helicopter dynamics",
         AHS Forum 1999) -->
    <property value="20.0"> fcs/flap-bw-rad_sec </property>

    <channel name="servos">
      <lag_filter name="collective-pos-norm">
        <input> fcs/collective-cmd-norm </input>
        <c1> fcs/servo-bw-rad_sec </c1>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </lag_filter>
      <lag_filter name="lon-cyclic-pos-norm">
        <input> fcs/lon-cyclic-cmd-norm </input>
        <c1> fcs/servo-bw-rad_sec </c1>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </lag_filter>
      <lag_filter name="lat-cyclic-pos-norm">
        <input> fcs/lat-cyclic-cmd-norm </input>
        <c1> fcs/servo-bw-rad_sec </c1>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </lag_filter>
      <lag_filter name="pedal-pos-norm">
        <input> fcs/pedal-cmd-norm </input>
        <c1> fcs/servo-bw-rad_sec </c1>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </lag_filter>
      <!-- rotor speed normalised to 850 rpm (spool-up lag) -->
      <lag_filter name="rotor-speed-norm">
        <input> fcs/rotor-engage-cmd </input>
        <c1> fcs/rotor-spool-bw-rad_sec </c1>
        <clipto> <min> 0 </min> <max> 1 </max> </clipto>
      </lag_filter>
    </channel>

    <channel name="rotor">
      <!-- Thrust command, lbf: T0 * sigma * n^2 * (1 + Kc * collective).
           T0 = 157 lbf (hover thrust = gross weight at sea level, collective 0);
           Kc = 0.6 per unit collective (thrust range 0.4..1.6 W): engineering estimate.
           sigma = rho / 0.0023769 slug/ft^3 (ISA sea-level density). -->
      <fcs_function name="rotor-thrust-cmd-lbs">
        <function>
          <product>
            <value> 157.0 </value> <!-- lbf: T0 -->
            <quotient>
              <property> atmosphere/rho-slugs_ft3 </property>
              <value> 0.0023769 </value> <!-- slug/ft^3: ISA sea-level density -->
            </quotient>
            <property> fcs/rotor-speed-norm </property>
            <property> fcs/rotor-speed-norm </property>
            <sum>
              <value> 1.0 </value>
              <product> <value> 0.6 </value> <property> fcs/collective-pos-norm </property> </product> <!-- per unit collective: Kc -->
            </sum>
          </product>
        </function>
      </fcs_function>
      <!-- inflow (thrust) lag -->
      <lag_filter name="rotor-thrust-lbs">
        <input> fcs/rotor-thrust-cmd-lbs </input>
        <c1> fcs/inflow-bw-rad_sec </c1>
      </lag_filter>
      <!-- Longitudinal flapping a1, rad (+ disc forward): lag with 1/tau_f
           (fcs/flap-bw-rad_sec), input A*lon + tau_f*q with A = 0.15 rad per unit
           cyclic (engineering estimate) and tau_f = 0.05 s (see fcs/flap-bw-rad_sec). -->
      <fcs_function name="flap-a1-input-rad">
        <function>
          <sum>
            <product> <value> 0.15 </value> <property> fcs/lon-cyclic-pos-norm </property> </product> <!-- rad per unit cyclic: A; s: tau_f -->
            <product> <value> 0.05 </value> <property> velocities/q-rad_sec </property> </product>
          </sum>
        </function>
      </fcs_function>
      <lag_filter name="flap-a1-rad">
        <input> fcs/flap-a1-input-rad </input>
        <c1> fcs/flap-bw-rad_sec </c1>
      </lag_filter>
      <!-- Lateral flapping b1, rad (+ disc right): B = 0.15 rad per unit cyclic,
           input B*lat - tau_f*p; same sources as a1 -->
      <fcs_function name="flap-b1-input-rad">
        <function>
          <sum>
            <product> <value> 0.15 </value> <property> fcs/lat-cyclic-pos-norm </property> </product> <!-- rad per unit cyclic: B; s: tau_f -->
            <product> <value> -0.05 </value> <property> velocities/p-rad_sec </property> </product>
          </sum>
        </function>
      </fcs_function>
      <lag_filter name="flap-b1-rad">
        <input> fcs/flap-b1-input-rad </input>
        <c1> fcs/flap-bw-rad_sec </c1>
      </lag_filter>
      <!-- Rotor forces in body axes, lbf: thrust tilted by the flapping
           (small angles), along -z; heave damping m*Zw*w with Zw = -0.7 1/s and
           m = 4.88 slug, i.e. -3.42 lbf/(ft/s) (engineering estimate; Mettler et al.
           1999 report Zw of order -0.6..-1 1/s for small helicopters), scaled by n. -->
      <fcs_function name="rotor-fx-lbs">
        <function>
          <product> <property> fcs/rotor-thrust-lbs </property> <property> fcs/flap-a1-rad </property> </product>
        </function>
      </fcs_function>
      <fcs_function name="rotor-fy-lbs">
        <function>
          <sum>
            <product> <property> fcs/rotor-thrust-lbs </property> <property> fcs/flap-b1-rad </property> </product>
            <!-- tail-rotor thrust pushes the tail to the right (+Y) -->
            <property> fcs/tail-thrust-lbs </property>
          </sum>
        </function>
      </fcs_function>
      <fcs_function name="rotor-fz-lbs">
        <function>
          <sum>
            <product> <value> -1.0 </value> <property> fcs/rotor-thrust-lbs </property> </product>
            <product>
              <value> -3.42 </value> <!-- lbf/(ft/s): m*Zw -->
              <property> velocities/w-aero-fps </property>
              <property> fcs/rotor-speed-norm </property>
            </product>
          </sum>
        </function>
      </fcs_function>
      <!-- Hub moment per rad of flapping, K = 330 ft*lbf/rad (spring K_beta plus
           thrust times hub height; gives L_b = K/Ixx = 165 1/s^2, near Mettler et al.
           1999's identified L_b ~ 166 1/s^2): engineering estimate. Scaled by n^2. -->
      <fcs_function name="rotor-roll-moment-lbsft">
        <function>
          <product>
            <value> 330.0 </value> <!-- ft*lbf/rad: K -->
            <property> fcs/flap-b1-rad </property>
            <property> fcs/rotor-speed-norm </property>
            <property> fcs/rotor-speed-norm </property>
          </product>
        </function>
      </fcs_function>
      <fcs_function name="rotor-pitch-moment-lbsft">
        <function>
          <product>
            <value> -330.0 </value> <!-- ft*lbf/rad: -K -->
            <property> fcs/flap-a1-rad </property>
            <property> fcs/rotor-speed-norm </property>
            <property> fcs/rotor-speed-norm </property>
          </product>
        </function>
      </fcs_function>
      <!-- Tail rotor thrust, lbf: (9 + 20 * pedal) * n^2. 9 lbf balances hover
           torque on the 6.2 ft tail arm; 20 lbf per unit pedal: engineering estimate. -->
      <fcs_function name="tail-thrust-lbs">
        <function>
          <product>
            <sum>
              <value> 9.0 </value> <!-- lbf: tail thrust at zero pedal -->
              <product> <value> 20.0 </value> <property> fcs/pedal-pos-norm </property> </product> <!-- lbf per unit pedal -->
            </sum>
            <property> fcs/rotor-speed-norm </property>
            <property> fcs/rotor-speed-norm </property>
          </product>
        </function>
      </fcs_function>
      <!-- Yaw moment, ft*lbf: main-rotor torque Q0*(T/T0)^1.5 with Q0 = 54.5 ft*lbf
           (momentum theory: induced power at 157 lbf on 81.7 ft^2, figure of merit
           0.65, 89 rad/s rotor speed: engineering estimate) minus tail arm
           6.2 ft (RMax tail-rotor arm, engineering estimate) times tail thrust. -->
      <fcs_function name="rotor-yaw-moment-lbsft">
        <function>
          <difference>
            <product>
              <value> 54.5 </value> <!-- ft*lbf: Q0 -->
              <pow>
                <quotient>
                  <max> <property> fcs/rotor-thrust-lbs </property> <value> 0.0 </value> </max>
                  <value> 157.0 </value> <!-- lbf: T0 -->
                </quotient>
                <value> 1.5 </value> <!-- dimensionless exponent (momentum theory) -->
              </pow>
            </product>
            <product> <value> 6.2 </value> <property> fcs/tail-thrust-lbs </property> </product> <!-- ft: tail arm -->
          </difference>
        </function>
      </fcs_function>
    </channel>
  </flight_control>

  <aerodynamics>
    <!-- Body-axis forces (X, Y, Z) and moments; all at the CG. -->
    <axis name="X">
      <!-- fuselage drag, flat-plate area 1.9 ft^2: engineering estimate, sized so that
           the model trims about 2 deg nose down at 50 ft/s (DESIGN.md prototype) -->
      <function name="aero/fx-drag-lbs">
        <product>
          <value> -0.95 </value>  <!-- 0.5 * 1.9 ft^2 -->
          <property> atmosphere/rho-slugs_ft3 </property>
          <property> velocities/u-aero-fps </property>
          <abs> <property> velocities/u-aero-fps </property> </abs>
        </product>
      </function>
    </axis>
    <axis name="Y">
      <!-- side drag, flat-plate area 4.0 ft^2, plus rotor translational damping
           m*Yv*v with Yv = -0.05 1/s (m = 4.88 slug): engineering estimate -->
      <function name="aero/fy-drag-lbs">
        <sum>
          <product>
            <value> -2.0 </value>  <!-- 0.5 * 4.0 ft^2 -->
            <property> atmosphere/rho-slugs_ft3 </property>
            <property> velocities/v-aero-fps </property>
            <abs> <property> velocities/v-aero-fps </property> </abs>
          </product>
          <product> <value> -0.244 </value> <property> velocities/v-aero-fps </property> </product> <!-- lbf/(ft/s): m*Yv -->
        </sum>
      </function>
    </axis>
    <axis name="Z">
      <!-- vertical drag of fuselage in the downwash, flat-plate area 3.0 ft^2: engineering estimate -->
      <function name="aero/fz-drag-lbs">
        <product>
          <value> -1.5 </value>  <!-- 0.5 * 3.0 ft^2 -->
          <property> atmosphere/rho-slugs_ft3 </property>
          <property> velocities/w-aero-fps </property>
          <abs> <property> velocities/w-aero-fps </property> </abs>
        </product>
      </function>
    </axis>
    <axis name="ROLL">
      <function name="aero/roll-moment-lbsft"> <value> 0.0 </value> </function> <!-- no fuselage roll moment (rotor moments are external reactions) -->
    </axis>
    <axis name="PITCH">
      <function name="aero/pitch-moment-lbsft"> <value> 0.0 </value> </function> <!-- no fuselage pitch moment (rotor moments are external reactions) -->
    </axis>
    <axis name="YAW">
      <!-- yaw damping Nr = -1 1/s * Izz = -5 ft*lbf per rad/s (tail rotor and fin): engineering estimate -->
      <function name="aero/yaw-damping-lbsft">
        <product> <value> -5.0 </value> <property> velocities/r-aero-rad_sec </property> </product> <!-- ft*lbf per rad/s: Nr*Izz -->
      </function>
    </axis>
  </aerodynamics>

  <external_reactions>
    <force name="rotor-x" frame="BODY">
      <function> <property> fcs/rotor-fx-lbs </property> </function>
      <location unit="IN"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
      <direction> <x> 1 </x> <y> 0 </y> <z> 0 </z> </direction>
    </force>
    <force name="rotor-y" frame="BODY">
      <function> <property> fcs/rotor-fy-lbs </property> </function>
      <location unit="IN"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
      <direction> <x> 0 </x> <y> 1 </y> <z> 0 </z> </direction>
    </force>
    <force name="rotor-z" frame="BODY">
      <function> <property> fcs/rotor-fz-lbs </property> </function>
      <location unit="IN"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
      <direction> <x> 0 </x> <y> 0 </y> <z> 1 </z> </direction>
    </force>
    <moment name="rotor-roll" frame="BODY">
      <function> <property> fcs/rotor-roll-moment-lbsft </property> </function>
      <direction> <x> 1 </x> <y> 0 </y> <z> 0 </z> </direction>
    </moment>
    <moment name="rotor-pitch" frame="BODY">
      <function> <property> fcs/rotor-pitch-moment-lbsft </property> </function>
      <direction> <x> 0 </x> <y> 1 </y> <z> 0 </z> </direction>
    </moment>
    <moment name="rotor-yaw" frame="BODY">
      <function> <property> fcs/rotor-yaw-moment-lbsft </property> </function>
      <direction> <x> 0 </x> <y> 0 </y> <z> 1 </z> </direction>
    </moment>
  </external_reactions>
</fdm_config>
