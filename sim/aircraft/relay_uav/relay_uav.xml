<?xml version="1.0"?>
<!--
  relay_uav: a small electric fixed-wing relay UAV for convoy-relay SITL.

  Size and weight: 3.0 kg, 2.0 m span, 0.25 m mean chord (S = 0.50 m^2, AR = 8),
  one 750 kV brushless motor on 4S (about 500 W at full throttle) with a 13x10 propeller in the nose. Wing loading 5.9 kg/m^2:
  stall (CL_max 1.12) about 8.4 m/s, cruise 20 m/s (CL 0.24), top speed above 30 m/s.

  SOURCES OF THE COEFFICIENTS
  [BM] R. W. Beard, T. W. McLain, "Small Unmanned Aircraft: Theory and Practice",
       Princeton University Press 2012, Appendix E ("Aerosonde UAV" parameters).
       Non-dimensional stability and control derivatives are taken from there, unchanged
       unless noted below: CL0 0.28, CL_alpha 3.45, CL_de 0.36 (sign adapted to JSBSim's
       trailing-edge-down positive elevator), Cm0 -0.02338, Cm_alpha -0.38, Cm_q -3.6,
       Cm_de -0.5, e 0.9, CY_beta -0.98, Cl_beta -0.12, Cl_p -0.26, Cl_r 0.14, Cl_da 0.08,
       Cn_beta 0.25, Cn_p 0.022, Cn_r -0.35, Cn_dr -0.032, Cn_da -0.011 (small adverse
       yaw, the value of the book's errata list). CY_dr 0.085 and Cl_dr 0.005 are derived
       from Cn_dr for OUR conventional fin (arm 0.75 m, centre of pressure 0.1 m above the
       CG): CY_dr = -Cn_dr b / l_fin, Cl_dr = CY_dr h_fin / b. [BM]'s CY_dr 0.17 and
       Cl_dr 0.105 belong to the Aerosonde's tail and made every rudder input mostly a
       side force and a roll.
  [DRAG] CD0 0.035: between [BM]'s parasitic 0.0437 (a 13.5 kg airframe with a large
       fuselage) and the 0.025-0.03 of clean 2 m foam/composite survey UAVs; induced drag
       CL^2/(pi e AR). Post-stall lift/drag shapes: flat-plate trend (CL ~0.8, CD rising
       with sin(alpha - alpha_stall)), 90 deg CD 1.28 (flat plate).
  [MASS] Inertias scaled from [BM]'s Aerosonde (Jx 0.8244, Jy 1.135, Jz 1.759,
       Jxz 0.1204 kg m^2 at 13.5 kg, 2.9 m span) by m * b^2 (factor 0.1057).
  [PROP] Engines/relay_prop_13x10.xml: APC 18x8E PER3 data (shipped with JSBSim) stretched
       to a 13x10 pitch ratio; see that file.
  Control surfaces: +-25 deg, servo lag 1/30 s, rate 6 rad/s (typical digital servos).
-->
<fdm_config name="relay_uav" version="2.0" release="BETA"
            xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
            xsi:noNamespaceSchemaLocation="http://jsbsim.sourceforge.net/JSBSim.xsd">
  <fileheader>
    <author>convoy-relay</author>
    <filecreationdate>2026-12-14</filecreationdate>
    <version>1.0</version>
    <description>3 kg, 2 m span electric relay UAV (coefficients from Beard and McLain, App. E)</description>
  </fileheader>

  <metrics>
    <wingarea unit="M2"> 0.50 </wingarea>
    <wingspan unit="M"> 2.0 </wingspan>
    <chord unit="M"> 0.25 </chord>
    <htailarea unit="M2"> 0.08 </htailarea>
    <htailarm unit="M"> 0.75 </htailarm>
    <vtailarea unit="M2"> 0.04 </vtailarea>
    <vtailarm unit="M"> 0.75 </vtailarm>
    <location name="AERORP" unit="M"> <x> 0.30 </x> <y> 0 </y> <z> 0 </z> </location>
    <location name="EYEPOINT" unit="M"> <x> 0.10 </x> <y> 0 </y> <z> 0.05 </z> </location>
    <location name="VRP" unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
  </metrics>

  <mass_balance>
    <ixx unit="KG*M2"> 0.0871 </ixx>
    <iyy unit="KG*M2"> 0.1200 </iyy>
    <izz unit="KG*M2"> 0.1859 </izz>
    <ixz unit="KG*M2"> 0.0127 </ixz>
    <emptywt unit="KG"> 3.0 </emptywt>
    <location name="CG" unit="M"> <x> 0.30 </x> <y> 0 </y> <z> 0 </z> </location>
  </mass_balance>

  <ground_reactions>
    <contact type="BOGEY" name="NOSE">
      <location unit="M"> <x> 0.05 </x> <y> 0 </y> <z> -0.12 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <rolling_friction> 0.05 </rolling_friction>
      <spring_coeff unit="N/M"> 1500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 80 </damping_coeff>
      <max_steer unit="DEG"> 0 </max_steer>
      <brake_group> NONE </brake_group>
      <retractable> 0 </retractable>
    </contact>
    <contact type="BOGEY" name="LEFT_MAIN">
      <location unit="M"> <x> 0.40 </x> <y> -0.15 </y> <z> -0.12 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <rolling_friction> 0.05 </rolling_friction>
      <spring_coeff unit="N/M"> 1500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 80 </damping_coeff>
      <max_steer unit="DEG"> 0 </max_steer>
      <brake_group> NONE </brake_group>
      <retractable> 0 </retractable>
    </contact>
    <contact type="BOGEY" name="RIGHT_MAIN">
      <location unit="M"> <x> 0.40 </x> <y> 0.15 </y> <z> -0.12 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <rolling_friction> 0.05 </rolling_friction>
      <spring_coeff unit="N/M"> 1500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 80 </damping_coeff>
      <max_steer unit="DEG"> 0 </max_steer>
      <brake_group> NONE </brake_group>
      <retractable> 0 </retractable>
    </contact>
  </ground_reactions>

  <propulsion>
    <engine file="relay_motor_bldc">
      <thruster file="relay_prop_13x10">
        <location unit="M"> <x> -0.02 </x> <y> 0 </y> <z> 0 </z> </location>
        <orient unit="DEG"> <roll> 0 </roll> <pitch> 0 </pitch> <yaw> 0 </yaw> </orient>
        <sense> 1 </sense>
        <p_factor> 0 </p_factor>
      </thruster>
    </engine>
  </propulsion>

  <flight_control name="relay_uav_fcs">
    <channel name="Pitch">
      <summer name="fcs/elevator-sum">
        <input> fcs/elevator-cmd-norm </input>
        <input> fcs/pitch-trim-cmd-norm </input>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </summer>
      <actuator name="fcs/elevator-actuator">
        <input> fcs/elevator-sum </input>
        <lag> 30 </lag>
        <rate_limit> 6 </rate_limit>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
        <output> fcs/elevator-pos-norm </output>
      </actuator>
      <aerosurface_scale name="fcs/elevator-scale">
        <input> fcs/elevator-pos-norm </input>
        <range> <min> -0.4363 </min> <max> 0.4363 </max> </range>
        <output> fcs/elevator-pos-rad </output>
      </aerosurface_scale>
    </channel>
    <channel name="Roll">
      <summer name="fcs/aileron-sum">
        <input> fcs/aileron-cmd-norm </input>
        <input> fcs/roll-trim-cmd-norm </input>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </summer>
      <actuator name="fcs/aileron-actuator">
        <input> fcs/aileron-sum </input>
        <lag> 30 </lag>
        <rate_limit> 6 </rate_limit>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
        <output> fcs/right-aileron-pos-norm </output>
      </actuator>
      <aerosurface_scale name="fcs/aileron-scale">
        <input> fcs/right-aileron-pos-norm </input>
        <range> <min> -0.4363 </min> <max> 0.4363 </max> </range>
        <output> fcs/right-aileron-pos-rad </output>
      </aerosurface_scale>
    </channel>
    <channel name="Yaw">
      <summer name="fcs/rudder-sum">
        <input> fcs/rudder-cmd-norm </input>
        <input> fcs/yaw-trim-cmd-norm </input>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </summer>
      <actuator name="fcs/rudder-actuator">
        <input> fcs/rudder-sum </input>
        <lag> 30 </lag>
        <rate_limit> 6 </rate_limit>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
        <output> fcs/rudder-pos-norm </output>
      </actuator>
      <aerosurface_scale name="fcs/rudder-scale">
        <input> fcs/rudder-pos-norm </input>
        <range> <min> -0.4363 </min> <max> 0.4363 </max> </range>
        <output> fcs/rudder-pos-rad </output>
      </aerosurface_scale>
    </channel>
  </flight_control>

  <aerodynamics>
    <axis name="LIFT">
      <function name="aero/force/lift_alpha">
        <description>Lift due to alpha [BM] CL0 + CL_alpha alpha, stall at 14 deg</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <table>
            <independentVar>aero/alpha-rad</independentVar>
            <tableData>
              -1.5708   0.0000
              -0.5236  -0.5000
              -0.3491  -0.5500
              -0.2618  -0.6200
              -0.2094  -0.4426
              -0.1396  -0.2017
              -0.0698   0.0391
               0.0000   0.2800
               0.0698   0.5209
               0.1396   0.7617
               0.2094   1.0026
               0.2443   1.1230
               0.2793   1.0200
               0.3142   0.9200
               0.3491   0.8600
               0.4363   0.8000
               0.5236   0.7800
               0.7854   0.8500
               1.5708   0.0000
            </tableData>
          </table>
        </product>
      </function>
      <function name="aero/force/lift_elevator">
        <description>Lift due to elevator [BM] CL_de</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>fcs/elevator-pos-rad</property>
          <value>0.36</value>
        </product>
      </function>
    </axis>

    <axis name="DRAG">
      <function name="aero/force/drag_alpha">
        <description>Drag: CD0 0.035 + CL^2/(pi e AR), e 0.9, AR 8; post-stall flat plate</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <table>
            <independentVar>aero/alpha-rad</independentVar>
            <tableData>
              -1.5708   1.2800
              -0.5236   0.2200
              -0.3491   0.1350
              -0.2618   0.0870
              -0.2094   0.0437
              -0.1396   0.0368
              -0.0698   0.0351
               0.0000   0.0385
               0.0698   0.0470
               0.1396   0.0607
               0.2094   0.0794
               0.2443   0.0908
               0.2793   0.1019
               0.3142   0.1143
               0.3491   0.1304
               0.4363   0.1778
               0.5236   0.2273
               0.7854   0.3760
               1.5708   1.2800
            </tableData>
          </table>
        </product>
      </function>
      <function name="aero/force/drag_beta">
        <description>Drag due to sideslip (0.2 beta^2, flat fuselage/fin estimate)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>aero/beta-rad</property>
          <property>aero/beta-rad</property>
          <value>0.2</value>
        </product>
      </function>
    </axis>

    <axis name="SIDE">
      <function name="aero/force/side_beta">
        <description>Side force due to beta [BM] CY_beta</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>aero/beta-rad</property>
          <value>-0.98</value>
        </product>
      </function>
      <function name="aero/force/side_rudder">
        <description>Side force due to rudder [BM] CY_dr (sign fixed)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>fcs/rudder-pos-rad</property>
          <value>0.085</value>
        </product>
      </function>
    </axis>

    <axis name="ROLL">
      <function name="aero/moment/roll_beta">
        <description>Roll due to beta [BM] Cl_beta</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/beta-rad</property>
          <value>-0.12</value>
        </product>
      </function>
      <function name="aero/moment/roll_p">
        <description>Roll damping [BM] Cl_p</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/bi2vel</property>
          <property>velocities/p-aero-rad_sec</property>
          <value>-0.26</value>
        </product>
      </function>
      <function name="aero/moment/roll_r">
        <description>Roll due to yaw rate [BM] Cl_r</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/bi2vel</property>
          <property>velocities/r-aero-rad_sec</property>
          <value>0.14</value>
        </product>
      </function>
      <function name="aero/moment/roll_aileron">
        <description>Roll due to aileron [BM] Cl_da</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>fcs/right-aileron-pos-rad</property>
          <value>0.08</value>
        </product>
      </function>
      <function name="aero/moment/roll_rudder">
        <description>Roll due to rudder [BM] Cl_dr</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>fcs/rudder-pos-rad</property>
          <value>0.005</value>
        </product>
      </function>
    </axis>

    <axis name="PITCH">
      <function name="aero/moment/pitch_basic">
        <description>Pitch moment [BM] Cm0 + Cm_alpha alpha (linear to 14 deg, nose-down break past stall)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <table>
            <independentVar>aero/alpha-rad</independentVar>
            <tableData>
              -1.5708   0.6000
              -0.2618   0.0761
               0.0000  -0.0234
               0.2443  -0.1162
               0.3491  -0.1900
               1.5708  -0.7000
            </tableData>
          </table>
        </product>
      </function>
      <function name="aero/moment/pitch_q">
        <description>Pitch damping [BM] Cm_q</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <property>aero/ci2vel</property>
          <property>velocities/q-aero-rad_sec</property>
          <value>-3.6</value>
        </product>
      </function>
      <function name="aero/moment/pitch_elevator">
        <description>Pitch due to elevator [BM] Cm_de</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <property>fcs/elevator-pos-rad</property>
          <value>-0.5</value>
        </product>
      </function>
    </axis>

    <axis name="YAW">
      <function name="aero/moment/yaw_beta">
        <description>Weathercock stability [BM] Cn_beta</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/beta-rad</property>
          <value>0.25</value>
        </product>
      </function>
      <function name="aero/moment/yaw_p">
        <description>Yaw due to roll rate [BM] Cn_p</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/bi2vel</property>
          <property>velocities/p-aero-rad_sec</property>
          <value>0.022</value>
        </product>
      </function>
      <function name="aero/moment/yaw_r">
        <description>Yaw damping [BM] Cn_r</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/bi2vel</property>
          <property>velocities/r-aero-rad_sec</property>
          <value>-0.35</value>
        </product>
      </function>
      <function name="aero/moment/yaw_aileron">
        <description>Adverse yaw [BM errata] Cn_da</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>fcs/right-aileron-pos-rad</property>
          <value>-0.011</value>
        </product>
      </function>
      <function name="aero/moment/yaw_rudder">
        <description>Yaw due to rudder [BM] Cn_dr</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>fcs/rudder-pos-rad</property>
          <value>-0.032</value>
        </product>
      </function>
    </axis>
  </aerodynamics>
</fdm_config>
