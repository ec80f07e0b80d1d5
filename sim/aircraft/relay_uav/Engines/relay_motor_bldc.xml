<?xml version="1.0"?>
<!--
  relay_motor_bldc: brushless outrunner for a 3 kg electric UAV (convoy-relay), on a
  4S pack. Figures of the 35xx/750 kV class used on 2 m survey planes (e.g. a
  "3536/750 kV" motor: 0.15 ohm with the ESC and wiring, 1.0 A no-load current; about 500 W maximum).
  JSBSim's brushless_dc_motor model (same form as engine/DJI_E305.xml shipped with
  JSBSim): torque from (V_throttle - omega/Kv)/R.
-->
<brushless_dc_motor name="relay_motor_bldc">
  <velocityconstant> 750 </velocityconstant>
  <coilresistance> 0.15 </coilresistance>
  <noloadcurrent> 1.0 </noloadcurrent>
  <maxvolts> 16.0 </maxvolts>
</brushless_dc_motor>
