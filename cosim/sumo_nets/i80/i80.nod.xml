<?xml version="1.0" encoding="UTF-8"?>
<!-- NGSIM I-80 study area (Emeryville, CA), plain-XML nodes.  World frame = SUMO coordinates [m]:
     x = 0.3048 * Local_Y along the direction of travel (x = 0: study-area entry), y = -0.3048 * Local_X
     (y = 0: left edge of lane 1, the HOV lane; y < 0 to the right).  See README.md for where each number
     comes from and which ones are approximate (n_gore, n_drop). -->
<nodes>
    <!-- upstream buffer (not recorded): 250 m, so that insertion still works when a jam backs up -->
    <node id="n_up"    x="-250.0" y="0.0"   type="priority"/>
    <!-- study area: x in [0, 503] m -->
    <node id="n_entry" x="0.0"    y="0.0"   type="priority"/>
    <!-- end of the Powell Street on-ramp gore: the ramp becomes the auxiliary lane (NGSIM lane 7) -->
    <node id="n_gore"  x="140.0"  y="0.0"   type="priority"/>
    <!-- end of the auxiliary lane (lane drop) -->
    <node id="n_drop"  x="250.0"  y="0.0"   type="priority"/>
    <node id="n_exit"  x="503.0"  y="0.0"   type="priority"/>
    <!-- downstream buffer (not recorded): 150 m; the recorder's bottleneck lowers its speed limit -->
    <node id="n_down"  x="653.0"  y="0.0"   type="priority"/>
    <!-- start of the on-ramp, as far upstream as the mainline buffer -->
    <node id="n_ramp"  x="-250.0" y="-37.0" type="priority"/>
</nodes>
